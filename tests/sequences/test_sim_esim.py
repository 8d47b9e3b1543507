"""ESIM event simulation: known-answer crossings, refractory period, noise, seeds, adaptive rendering."""

from itertools import pairwise

import numpy as np
import pytest

from core.errors import ConfigError, InputError
from geometry.camera import CameraModel, PinholeCamera, dsi_virtual_camera
from geometry.se3 import make_pose
from geometry.so3 import exp_so3
from geometry.trajectory import Trajectory
from sequences.synthetic import (
    EventSimConfig,
    EventSimulator,
    LogIntensityEventEmitter,
    SceneBuilder,
    Texture,
    ground_truth_depth,
    max_flow_px,
    pixel_rays,
    render,
    simulate,
    simulate_events,
    simulate_stereo,
)

EXACT = {"threshold_sigma": 0.0, "noise_rate_hz": 0.0, "refractory_us": 0}
K = np.array([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])
CAM = CameraModel(K, [-0.05, 0.02, 0.0, 0.0], "radtan", (32, 24))


def ramp(emitter, slope_per_us, t_end_us, step_us, offset=0.0):
    """Feed L(t) = offset + slope t at t = 0, step, ..., t_end; return all events."""
    emitter.reset(np.full((1, 1), offset), 0)
    out = [
        emitter.step(np.full((1, 1), offset + slope_per_us * t), t)
        for t in range(step_us, t_end_us + 1, step_us)
    ]
    return tuple(np.concatenate(a) for a in zip(*out, strict=True))


def test_log_ramp_gives_one_event_per_threshold_at_the_interpolated_time():
    em = LogIntensityEventEmitter((1, 1), EventSimConfig(**EXACT))
    t, pix, p = ramp(em, 1.0 / 1000, 1000, 70)  # L goes 0 -> 1.0 over 1000 µs, renders every 70 µs
    np.testing.assert_array_equal(t, [300, 600, 900])
    np.testing.assert_array_equal(p, [1, 1, 1])
    np.testing.assert_array_equal(pix, [0, 0, 0])
    assert em.ref[0, 0] == pytest.approx(0.9)


def test_polarity_follows_the_sign_of_the_change():
    cfg = EventSimConfig(**{**EXACT, "contrast_threshold_on": 0.2, "contrast_threshold_off": 0.25})
    em = LogIntensityEventEmitter((1, 1), cfg)
    t, _, p = ramp(em, -1.0 / 1000, 1000, 100)
    np.testing.assert_array_equal(t, [250, 500, 750, 1000])
    assert np.all(p == -1)
    # a sine: every event's polarity matches the sign of dL/dt at its time
    em.reset(np.zeros((1, 1)), 0)
    ts, ps = [], []
    for k in range(1, 401):
        tk = 10 * k
        et, _, ep = em.step(np.full((1, 1), 1.5 * np.sin(2 * np.pi * tk / 2000.0)), tk)
        ts.append(et)
        ps.append(ep)
    ts, ps = np.concatenate(ts), np.concatenate(ps)
    assert len(ts) > 40 and np.all(np.diff(ts) >= 0)
    slope = np.cos(2 * np.pi * ts / 2000.0)
    assert np.all(ps[np.abs(slope) > 0.05] == np.sign(slope[np.abs(slope) > 0.05]))


def test_refractory_period_drops_crossings_but_moves_the_reference():
    base = {**EXACT, "contrast_threshold_on": 0.1}
    t_all, _, _ = ramp(LogIntensityEventEmitter((1, 1), EventSimConfig(**base)), 1e-3, 1050, 50)
    np.testing.assert_array_equal(t_all, np.arange(100, 1001, 100))
    em = LogIntensityEventEmitter((1, 1), EventSimConfig(**{**base, "refractory_us": 250}))
    t, _, _ = ramp(em, 1e-3, 1050, 50)
    np.testing.assert_array_equal(t, [100, 400, 700, 1000])
    assert em.ref[0, 0] == pytest.approx(1.0)


def test_per_pixel_thresholds_are_normal_and_clipped():
    cfg = EventSimConfig(contrast_threshold_on=0.3, contrast_threshold_off=0.5, threshold_sigma=0.03)
    em = LogIntensityEventEmitter((200, 100), cfg)
    assert em.c_on.mean() == pytest.approx(0.3, abs=0.002) and em.c_on.std() == pytest.approx(0.03, rel=0.05)
    assert em.c_off.mean() == pytest.approx(0.5, abs=0.002)
    wide = LogIntensityEventEmitter((100, 100), EventSimConfig(threshold_sigma=0.5, threshold_min=0.05))
    assert wide.c_on.min() == 0.05


def plane(level_amp=0.8, z=3.0, seed=11):
    tex = Texture(blocks_amp=level_amp, blocks_cell=(0.6, 0.6), blocks_octaves=3, blocks_rotate=True)
    return SceneBuilder(seed=seed).add_rect((0, 0, z), (1, 0, 0), (0, 1, 0), 30, 30, tex).build()


def static(duration_us=1_000_000):
    return Trajectory(np.array([0, duration_us]), np.stack([np.eye(4), np.eye(4)]))


def sliding(speed_mps, duration_us=100_000, yaw_rate=0.0):
    t = np.linspace(0, duration_us, 11).astype(np.int64)
    s = t / 1e6
    poses = make_pose(
        exp_so3(np.outer(s * yaw_rate, [0.0, 1.0, 0.0])), np.outer(s * speed_mps, [1.0, 0.0, 0.0])
    )
    return Trajectory(t, poses)


def test_static_scene_gives_no_events_and_noise_at_the_configured_rate():
    scene = plane()
    quiet = simulate_events(scene, CAM, static(200_000), 0, 200_000, EventSimConfig(noise_rate_hz=0.0))
    assert len(quiet) == 0
    cfg = EventSimConfig(noise_rate_hz=20.0, seed=4)
    ev = simulate_events(scene, CAM, static(), 0, 1_000_000, cfg)
    expected = 20.0 * 32 * 24  # rate x pixels x 1 s
    assert abs(len(ev) - expected) < 4 * np.sqrt(expected)
    assert abs(np.mean(ev.p > 0) - 0.5) < 0.05
    assert ev.t_us.min() >= 0 and ev.t_us.max() < 1_000_000
    assert len(np.unique(ev.y.astype(int) * 32 + ev.x)) > 0.9 * 32 * 24


def test_same_seed_same_events_other_seed_other_events():
    scene, traj = plane(), sliding(5.0)
    cfg = EventSimConfig(noise_rate_hz=5.0, seed=9)
    a = simulate_events(scene, CAM, traj, 0, 100_000, cfg)
    b = simulate_events(scene, CAM, traj, 0, 100_000, cfg)
    c = simulate_events(scene, CAM, traj, 0, 100_000, EventSimConfig(noise_rate_hz=5.0, seed=10))
    assert len(a) > 500
    for name in ("t_us", "x", "y", "p"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert len(a) != len(c) or np.any(a.t_us != c.t_us)
    assert a.t_us.dtype == np.int64 and np.all(np.diff(a.t_us) >= 0)


def numpy_flow(camera, depth, T_a, T_b):
    """Reference: the largest pixel motion of the points seen at pose a (all pixels, plain NumPy)."""
    rays = pixel_rays(camera).reshape(-1, 3).astype(np.float64)
    d = depth.reshape(-1).astype(np.float64)
    ok = np.isfinite(d)
    X = rays[ok] * d[ok, None]
    Xw = X @ T_a[:3, :3].T + T_a[:3, 3]
    Xb = (Xw - T_b[:3, 3]) @ T_b[:3, :3]
    return np.max(np.linalg.norm(camera.project(Xb) - camera.project(X), axis=1))


def test_adaptive_rendering_keeps_the_flow_within_one_pixel():
    scene = plane(z=2.0)
    traj = sliding(2.0, yaw_rate=0.6)
    cfg = EventSimConfig(max_flow_px=1.0, flow_stride=1, max_render_interval_us=100_000)
    res = simulate(scene, CAM, traj, 0, 100_000, cfg)
    times = res.render_times_us
    assert times[0] == 0 and times[-1] == 100_000 and np.all(np.diff(times) > 0)
    assert np.all(res.max_flow_px <= 1.0)
    flows = []
    for ta, tb in pairwise(times):
        Ta, Tb = traj.interpolate(ta), traj.interpolate(tb)
        flows.append(numpy_flow(CAM, render(scene, pixel_rays(CAM), Ta)[1], Ta, Tb))
    flows = np.array(flows)
    assert flows.max() <= 1.0 + 1e-6
    assert np.median(flows) > 0.6  # and not wastefully dense
    # the expected render count: total flow (~1 px per render)
    assert len(times) - 1 == pytest.approx(flows.sum() / 0.9, rel=0.25)


def test_flow_bound_has_the_analytic_value():
    pin = CameraModel(K, [], "none", (32, 24))
    depth = np.full((24, 32), 4.0)
    rays = pixel_rays(pin)
    shift = make_pose(np.eye(3), [0.2, 0.0, 0.0])  # 0.2 m sideways at Z = 4 m: f * 0.2 / 4 = 1.5 px
    assert max_flow_px(pin, rays, depth, np.eye(4), shift) == pytest.approx(1.5, rel=1e-6)
    turn = make_pose(exp_so3(np.array([0.0, 0.01, 0.0])), np.zeros(3))  # sky: rotation only
    sky = np.full((24, 32), np.inf)
    flow = max_flow_px(pin, rays, sky, np.eye(4), turn)
    assert 30.0 * np.tan(0.01) <= flow <= 30.0 * np.tan(0.01) * 1.5  # larger off-axis than at the centre
    assert max_flow_px(pin, rays, sky, np.eye(4), shift) == 0.0


def total_variation(scene, traj, t1_us, step_us=100):
    """Sum over pixels of the total variation of L(t), from dense renders (0.02 px apart)."""
    rays = pixel_rays(CAM)
    logs = np.stack([render(scene, rays, traj.interpolate(t))[0] for t in range(0, t1_us + 1, step_us)])
    return float(np.abs(np.diff(logs.astype(np.float64), axis=0)).sum())


def dense_reference_count(scene, traj, t1_us, cfg, step_us=50):
    """Events of the per-pixel emitter fed with renders every 0.05 px of motion (no adaptivity)."""
    rays = pixel_rays(CAM)
    em = LogIntensityEventEmitter(CAM.shape_hw, cfg)
    em.reset(render(scene, rays, traj.interpolate(0))[0], 0)
    return sum(
        len(em.step(render(scene, rays, traj.interpolate(t))[0], t)[0])
        for t in range(step_us, t1_us + 1, step_us)
    )


@pytest.mark.parametrize("factor_kind", ["speed", "gradient"])
def test_event_count_scales_with_gradient_times_motion(factor_kind):
    c = 0.05
    cfg = EventSimConfig(contrast_threshold_on=c, contrast_threshold_off=c, **EXACT)
    counts = []
    for f in (1.0, 2.0):
        tex = Texture(
            blocks_amp=0.8 * (f if factor_kind == "gradient" else 1.0),
            blocks_cell=(0.6, 0.6),
            blocks_octaves=1,
        )
        scene = SceneBuilder(seed=11).add_rect((0, 0, 3.0), (1, 0, 0), (0, 1, 0), 30, 30, tex).build()
        traj = sliding(20.0 * (f if factor_kind == "speed" else 1.0), duration_us=50_000)  # 10 or 20 px
        n = len(simulate_events(scene, CAM, traj, 0, 50_000, cfg))
        counts.append(n)
        # one event per threshold of log change (quantisation loses < 1 per monotone run) ...
        assert n == pytest.approx(total_variation(scene, traj, 50_000) / c, rel=0.2)
        # ... and the adaptive renders (~1 px apart) lose nothing against renders 0.05 px apart
        assert n == pytest.approx(dense_reference_count(scene, traj, 50_000, cfg), rel=0.02)
    assert counts[0] > 2000
    assert counts[1] / counts[0] == pytest.approx(2.0, rel=0.15)


def test_event_count_falls_as_the_threshold_rises():
    scene, traj = plane(), sliding(5.0)
    counts = [
        len(
            simulate_events(
                scene, CAM, traj, 0, 50_000, EventSimConfig(contrast_threshold_on=c, contrast_threshold_off=c)
            )
        )
        for c in (0.15, 0.3, 0.6)
    ]
    assert counts[0] > counts[1] > counts[2] > 0


def test_chunked_simulation_keeps_the_state_and_half_open_windows():
    scene, traj = plane(), sliding(5.0)
    sim = EventSimulator(scene, CAM, EventSimConfig(noise_rate_hz=0.0))
    sim.reset(traj, 0)
    a = sim.advance(traj, 40_000)
    b = sim.advance(traj, 100_000)
    whole = simulate_events(scene, CAM, traj, 0, 100_000, EventSimConfig(noise_rate_hz=0.0))
    assert a.t_us.max() < 40_000 <= b.t_us.min()
    assert (len(a) + len(b)) == pytest.approx(len(whole), rel=0.03)


def test_stereo_left_equals_mono_and_right_sees_the_shifted_view():
    scene, traj = plane(), sliding(5.0)
    T_lr = make_pose(np.eye(3), [0.1, 0.0, 0.0])
    cfg = EventSimConfig(seed=3)
    left, right = simulate_stereo(scene, CAM, CAM, T_lr, traj, 0, 50_000, cfg)
    mono = simulate_events(scene, CAM, traj, 0, 50_000, cfg)
    np.testing.assert_array_equal(left.t_us, mono.t_us)
    np.testing.assert_array_equal(left.x, mono.x)
    assert len(right) > 100 and (len(right) != len(left) or np.any(right.x != left.x))
    # the right camera at +0.1 m looks at the plane (z = 3) 1 px (f 30 * 0.1 / 3) further along x
    shifted = simulate_events(scene, CAM, traj.right_multiply(T_lr), 0, 50_000, cfg)
    assert len(shifted) == pytest.approx(len(right), rel=0.1)


def test_ground_truth_depth_in_the_dsi_frame():
    P = np.array([[25.0, 0.0, 16.0], [0.0, 25.0, 12.0], [0.0, 0.0, 1.0]])
    cam = dsi_virtual_camera(P, (32, 24))
    depth = ground_truth_depth(plane(z=3.0), cam, sliding(5.0), [0, 50_000, 100_000])
    assert depth.shape == (3, 24, 32) and depth.dtype == np.float32
    np.testing.assert_allclose(depth, 3.0, rtol=1e-6)
    tilted = make_pose(exp_so3(np.array([0.0, 1.2, 0.0])), np.zeros(3))  # looks away: partly sky
    sky = ground_truth_depth(plane(z=3.0, seed=1), cam, Trajectory([0, 1], np.stack([tilted, tilted])), [0])
    assert np.isnan(sky).any() and np.isfinite(sky).any()


def test_bad_inputs_raise_clear_errors():
    scene, traj = plane(), sliding(5.0)
    with pytest.raises(InputError, match="t1_us"):
        simulate_events(scene, CAM, traj, 1000, 1000)
    with pytest.raises(InputError, match="trajectory covers"):
        simulate_events(scene, CAM, traj, 0, 200_000)
    with pytest.raises(InputError, match="CameraModel"):
        simulate_events(scene, PinholeCamera(30, 30, 16, 12, (32, 24)), traj, 0, 1000)
    with pytest.raises(ConfigError, match="contrast_threshold_on"):
        EventSimConfig(contrast_threshold_on=0.0)
    with pytest.raises(ConfigError, match="refractory_us"):
        EventSimConfig(refractory_us=-1)
    with pytest.raises(ConfigError, match="min_render_interval_us"):
        EventSimConfig(min_render_interval_us=100, max_render_interval_us=10)
    em = LogIntensityEventEmitter((2, 2), EventSimConfig())
    with pytest.raises(InputError, match="reset"):
        em.step(np.zeros((2, 2)), 10)
    em.reset(np.zeros((2, 2)), 0)
    with pytest.raises(InputError, match="shape"):
        em.step(np.zeros((3, 2)), 10)
    with pytest.raises(InputError, match="increase"):
        em.step(np.zeros((2, 2)), 0)
    with pytest.raises(InputError, match="NaN"):
        em.step(np.full((2, 2), np.nan), 10)
    with pytest.raises(InputError, match="T_left_right"):
        simulate_stereo(scene, CAM, CAM, np.eye(3), traj, 0, 1000)


def ground(seed=5):
    """A textured ground plane 1.2 m below a camera looking slightly down: motion falls with depth."""
    tex = Texture(blocks_amp=0.9, blocks_cell=(0.4, 0.4), blocks_octaves=2, blocks_rotate=True)
    return SceneBuilder(seed=seed).add_rect((0, 1.2, 10), (1, 0, 0), (0, 0, 1), 40, 40, tex).build()


def forward(speed_mps, duration_us=60_000):
    t = np.linspace(0, duration_us, 7).astype(np.int64)
    return Trajectory(t, make_pose(np.eye(3)[None].repeat(7, 0), np.outer(t / 1e6 * speed_mps, [0, 0, 1.0])))


CAM64 = CameraModel(np.array([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]]), [], "none", (64, 48))


def test_per_tile_renders_sample_every_pixel_as_often_as_needed():
    scene, traj = ground(), forward(10.0, 100_000)
    cfg = {**EXACT, "contrast_threshold_on": 0.05, "contrast_threshold_off": 0.05}
    runs = {}
    for tiled in (True, False):
        sim = EventSimulator(scene, CAM64, EventSimConfig(per_tile_renders=tiled, **cfg))
        sim.reset(traj, 0)
        runs[tiled] = (sim.advance(traj, 100_000), sim)
    (ev_t, sim_t), (ev_f, sim_f) = runs[True], runs[False]
    n_tiles = 4 * 3
    assert sim_f.tiles_rendered == n_tiles * len(sim_f.render_times_us)
    # the slow (far) tiles are rendered less often than the fastest ones ...
    assert sim_t.tiles_rendered < 0.6 * sim_f.tiles_rendered
    # ... but never later than the flow bound allows, and the events agree with whole-image renders
    assert max(sim_t.interval_flows_px) <= 1.0
    assert len(ev_f) > 2000
    assert len(ev_t) == pytest.approx(len(ev_f), rel=0.03)
    assert np.all(np.diff(ev_t.t_us) >= 0) and ev_t.t_us.max() < 100_000
    on_t, on_f = np.mean(ev_t.p > 0), np.mean(ev_f.p > 0)
    assert on_t == pytest.approx(on_f, abs=0.02)
    # per pixel, the same number of events up to about one per pixel and threshold
    hist = [np.bincount(e.y.astype(int) * 64 + e.x, minlength=64 * 48) for e in (ev_t, ev_f)]
    assert np.mean(np.abs(hist[0] - hist[1]) <= 1) > 0.95


def test_event_polarity_matches_the_sign_of_the_intensity_change():
    # one octave of 0.6 m cells at 3 m (8 px) and a 2 px slide: each pixel crosses at most one edge,
    # so its log intensity changes monotonically and every event has the sign of that change
    tex = Texture(blocks_amp=1.5, blocks_cell=(0.6, 0.6), blocks_octaves=1)
    scene = SceneBuilder(seed=3).add_rect((0, 0, 3.0), (1, 0, 0), (0, 1, 0), 30, 30, tex).build()
    traj = sliding(2.0, duration_us=100_000)  # 0.2 m / 3 m * 30 px = 2 px
    ev = simulate_events(scene, CAM, traj, 0, 100_000, EventSimConfig(**EXACT))
    rays = pixel_rays(CAM)
    change = render(scene, rays, traj.interpolate(100_000))[0] - render(scene, rays, traj.interpolate(0))[0]
    assert len(ev) > 100 and 0.2 < np.mean(ev.p > 0) < 0.8
    np.testing.assert_array_equal(ev.p, np.sign(change[ev.y, ev.x]).astype(np.int8))
