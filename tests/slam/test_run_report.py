"""The offline / online report text: the real-time factors, with and without the online loop's fields."""

from slam.run_report import tracking_markdown

ERRORS = {
    "ate_rmse_m": 0.05, "are_rmse_deg": 0.3, "alignment": "se3", "num_pairs": 90, "scale": 1.0,
    "alignment_conditioning": 0.5, "unaligned": {"ate_rmse_m": 0.06, "are_rmse_deg": 0.4},
}  # fmt: skip


def report(**tracking):
    base = {**ERRORS, "frames": 94, "lost": 2, "realtime_factor": 0.97}
    return {"sequence": "s", "mode": "online", "cameras": "stereo", "map_source": "derdnet",
            "tracking": {**base, **tracking}}  # fmt: skip


def test_online_report_gives_both_factors_and_the_bootstrap():
    text = tracking_markdown(report(loop_realtime_factor=2.81, keyframes=10, bootstrap_s=1.96))
    assert "2 of 94 frames LOST; real-time factor 0.97 (tracking), 2.81 (whole loop, 10 keyframes" in text
    assert "after a 2.0 s bootstrap)." in text


def test_an_online_report_without_bootstrap_time_still_reads():
    text = tracking_markdown(report(loop_realtime_factor=3.5, keyframes=9))
    assert "3.50 (whole loop, 9 keyframes)." in text and "bootstrap" not in text
    assert "0.97 (tracking)." in tracking_markdown(report())
