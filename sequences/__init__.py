"""Every file format and data source: DSEC, MVSEC, synthetic scenes, trajectories, DSI files."""
