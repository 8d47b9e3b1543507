"""Command-line entry points (``slam-dsi``; ``slam-run``, ``slam-eval`` and ``slam-train`` follow)."""
