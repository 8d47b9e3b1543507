import itertools
import tracemalloc

import h5py
import hdf5plugin
import numpy as np
import pytest

from core.errors import InputError
from events import EventArray
from sequences.dsec import DsecEventFile, write_dsec_events
from sequences.dsec.events import DsecEventWriter, ms_to_idx_table

T_OFFSET_US = 36_470_599_680
SENSOR_WH = (640, 480)


def synthetic_events(rng, n=40_000, span_us=350_000, start_rel_us=1_234):
    """Sorted events with bursts of equal stamps, a gap of empty milliseconds, on the DSEC clock."""
    t = np.sort(rng.integers(0, span_us, size=n)) + start_rel_us
    t[n // 3 : n // 3 + 500] = t[n // 3]  # many events at one µs
    t[t > 200_000] += 20_000  # 20 ms without events
    x = rng.integers(0, SENSOR_WH[0], size=n)
    y = rng.integers(0, SENSOR_WH[1], size=n)
    p = rng.choice([-1, 1], size=n)
    return EventArray(t + T_OFFSET_US, x, y, p, SENSOR_WH)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    rng = np.random.default_rng(11)
    events = synthetic_events(rng)
    path = tmp_path_factory.mktemp("dsec") / "events.h5"
    write_dsec_events(path, events, T_OFFSET_US, chunk_events=4096)
    return path, events


def assert_same_events(a, b):
    for name in ("t_us", "x", "y", "p"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert getattr(a, name).dtype == getattr(b, name).dtype, name


def test_write_then_read_everything(written):
    path, events = written
    with DsecEventFile(path) as f:
        assert f.t_offset_us == T_OFFSET_US
        assert f.num_events == len(events)
        assert f.sensor_wh == SENSOR_WH
        assert f.time_range_us == (events.start_us, events.end_us)
        assert_same_events(f.read(events.start_us, events.end_us + 1), events)
        assert_same_events(f.read(0, 2**62), events)


def test_file_layout_is_dsec(written):
    path, events = written
    with h5py.File(path, "r") as f:
        dtypes = {
            name: f[name].dtype for name in ("events/x", "events/y", "events/p", "events/t", "ms_to_idx")
        }
        assert dtypes == {
            "events/x": np.uint16,
            "events/y": np.uint16,
            "events/p": np.uint8,
            "events/t": np.uint32,
            "ms_to_idx": np.uint64,
        }
        assert f["t_offset"].shape == () and f["t_offset"].dtype == np.int64
        assert f["events/t"].chunks == (4096,)
        # Blosc (filter 32001) with the ZSTD codec: the last of its cd_values is the codec, 5 = zstd
        for name in ("events/x", "events/y", "events/p", "events/t", "ms_to_idx"):
            assert f[name]._filters[str(hdf5plugin.BLOSC_ID)][6] == 5, name
        np.testing.assert_array_equal(f["events/p"][:], (events.p > 0).astype(np.uint8))
        t = f["events/t"][:].astype(np.int64)
        ms_to_idx = f["ms_to_idx"][:].astype(np.int64)
    np.testing.assert_array_equal(t + T_OFFSET_US, events.t_us)
    assert len(ms_to_idx) == t[-1] // 1000 + 1
    ms = np.arange(len(ms_to_idx)) * 1000
    assert ms_to_idx[0] == 0
    assert np.all(t[ms_to_idx] >= ms)
    inner = ms_to_idx > 0
    assert np.all(t[ms_to_idx[inner] - 1] < ms[inner])


def test_windows_match_brute_force_slicing(written):
    path, events = written
    rng = np.random.default_rng(2)
    start, end = events.start_us, events.end_us
    t0 = rng.integers(start - 30_000, end + 30_000, size=300)
    length = rng.choice([0, 1, 7, 999, 1000, 1001, 25_000, 400_000], size=300)
    edges = [
        (start, start),  # empty
        (start - 10_000, start),  # ends right before the first event
        (start - 10_000, start + 1),
        (end, end + 1),  # only the last event(s)
        (end + 1, end + 50_000),  # after the recording
        (T_OFFSET_US - 5_000, T_OFFSET_US + 3_000),  # before the recording
        (T_OFFSET_US + 201_000, T_OFFSET_US + 219_000),  # inside the gap
        (T_OFFSET_US + 200_000, T_OFFSET_US + 222_000),  # whole milliseconds around the gap
    ]
    with DsecEventFile(path) as f:
        for a, b in [*zip(t0.tolist(), (t0 + length).tolist(), strict=True), *edges]:
            assert_same_events(f.read(a, b), events.slice_time(a, b))


def test_read_touches_only_the_window(written, monkeypatch):
    path, events = written
    sizes = []
    read = DsecEventFile._read

    def spy(self, name, dset, index):
        out = read(self, name, dset, index)
        if name == "events/t":
            sizes.append(out.size)
        return out

    with DsecEventFile(path) as f:
        monkeypatch.setattr(DsecEventFile, "_read", spy)
        t0 = events.start_us + 100_500
        window = f.read(t0, t0 + 3_000)
    per_ms = len(events) / 370
    assert len(window) > 0 and max(sizes) < len(window) + 3 * per_ms


def test_reversed_window_and_closed_file(written):
    path, events = written
    f = DsecEventFile(path)
    with pytest.raises(InputError, match="before its start"):
        f.read(events.end_us, events.start_us)
    with pytest.raises(InputError, match="integer µs"):
        f.read(1.5, 2.5)
    f.close()
    with pytest.raises(InputError, match="closed"):
        f.read(events.start_us, events.end_us)


def test_events_outside_sensor_name_the_file(written):
    path, _ = written
    with (
        DsecEventFile(path, sensor_wh=(320, 240)) as f,
        pytest.raises(InputError, match=r"events\.h5.*outside"),
    ):
        f.read(0, 2**62)


def test_empty_recording(tmp_path):
    path = tmp_path / "events.h5"
    write_dsec_events(path, EventArray.empty(SENSOR_WH), T_OFFSET_US)
    with DsecEventFile(path) as f:
        assert f.num_events == 0
        assert len(f.read(0, 2**62)) == 0
        with pytest.raises(InputError, match="no events"):
            _ = f.time_range_us


def test_ms_to_idx_table_small_example():
    np.testing.assert_array_equal(ms_to_idx_table(np.array([0, 5, 999, 1000, 1000, 3500])), [0, 3, 5, 5])


def test_missing_file_shows_the_expected_layout(tmp_path):
    with pytest.raises(
        InputError, match=r"not found: .*events\.h5\. Expected the layout <seq>/events/left/events\.h5"
    ):
        DsecEventFile(tmp_path / "events.h5")
    with pytest.raises(InputError, match=r"is a folder"):
        DsecEventFile(tmp_path)


def test_truncated_file_names_it(written, tmp_path):
    path, _ = written
    data = path.read_bytes()
    cut = tmp_path / "cut_events.h5"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"cut_events\.h5.*truncated"):
        DsecEventFile(cut)
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all")
    with pytest.raises(InputError, match=r"junk\.h5"):
        DsecEventFile(junk)


def test_corrupt_chunk_names_the_file(tmp_path):
    path = tmp_path / "events.h5"
    events = synthetic_events(np.random.default_rng(4), n=5000)
    write_dsec_events(path, events, T_OFFSET_US, chunk_events=1000)
    with h5py.File(path, "r") as f:
        offset = f["events/x"].id.get_chunk_info(2).byte_offset
    data = bytearray(path.read_bytes())
    data[offset : offset + 64] = b"\xff" * 64
    path.write_bytes(bytes(data))
    with (
        DsecEventFile(path) as f,
        pytest.raises(InputError, match=r"events\.h5: reading 'events/x' failed.*corrupt"),
    ):
        f.read(0, 2**62)


def test_missing_dataset_is_named(tmp_path):
    path = tmp_path / "events.h5"
    with h5py.File(path, "w") as f:
        f["events/x"] = np.zeros(3, np.uint16)
        f["t_offset"] = np.int64(0)
    with pytest.raises(
        InputError, match=r"lacks the dataset\(s\) \['events/y', 'events/p', 'events/t', 'ms_to_idx'\]"
    ):
        DsecEventFile(path)


def test_missing_blosc_plugin_says_install_hdf5plugin(written):
    path, _ = written
    h5py.h5z.unregister_filter(hdf5plugin.BLOSC_ID)
    try:
        with pytest.raises(InputError, match=r"events\.h5: cannot decompress .*pip install hdf5plugin"):
            DsecEventFile(path)
    finally:
        hdf5plugin.register("blosc", force=True)
    assert h5py.h5z.filter_avail(hdf5plugin.BLOSC_ID)


def test_writer_checks_the_uint32_range_and_is_atomic(tmp_path):
    events = synthetic_events(np.random.default_rng(1), n=100)
    path = tmp_path / "events.h5"
    with pytest.raises(InputError, match="outside uint32"):
        write_dsec_events(path, events, events.start_us + 1)
    with pytest.raises(InputError, match="outside uint32"):
        write_dsec_events(path, events, events.start_us - 2**32)
    with pytest.raises(InputError, match="integer"):
        write_dsec_events(path, events, 1.5)
    assert list(tmp_path.iterdir()) == []
    write_dsec_events(path, events, events.start_us)
    assert [p.name for p in tmp_path.iterdir()] == ["events.h5"]


def test_failed_write_leaves_no_partial_file(tmp_path, monkeypatch):
    events = synthetic_events(np.random.default_rng(1), n=100)
    path = tmp_path / "events.h5"
    create = __import__("sequences.dsec.events", fromlist=["_create"])._create
    calls = []

    def fail_on_third(*args, **kwargs):
        calls.append(args[1])
        if len(calls) == 3:
            raise OSError("disk full")
        create(*args, **kwargs)

    monkeypatch.setattr("sequences.dsec.events._create", fail_on_third)
    with pytest.raises(OSError, match="disk full"):
        write_dsec_events(path, events, events.start_us)
    assert list(tmp_path.iterdir()) == []


def _datasets(path):
    """name -> (dtype, shape, chunks, filters, values, raw bytes of every stored chunk)."""
    out = {}
    with h5py.File(path, "r") as f:
        for name in ("events/x", "events/y", "events/p", "events/t", "ms_to_idx", "t_offset"):
            d = f[name]
            chunks = (
                []
                if d.chunks is None
                else [
                    d.id.read_direct_chunk(d.id.get_chunk_info(i).chunk_offset)[1]
                    for i in range(d.id.get_num_chunks())
                ]
            )
            out[name] = (d.dtype, d.shape, d.chunks, d._filters, d[()], chunks)
    return out


def assert_same_files(a, b):
    da, db = _datasets(a), _datasets(b)
    assert da.keys() == db.keys()
    for name in da:
        (dt_a, sh_a, ch_a, fi_a, v_a, raw_a), (dt_b, sh_b, ch_b, fi_b, v_b, raw_b) = da[name], db[name]
        assert (dt_a, sh_a, ch_a, fi_a) == (dt_b, sh_b, ch_b, fi_b), name
        np.testing.assert_array_equal(v_a, v_b, err_msg=name)
        assert raw_a == raw_b, f"{name}: compressed chunks differ"


def _blocks(events, cuts):
    edges = [0, *sorted(cuts), len(events)]
    return [events.slice_count(a, b) for a, b in itertools.pairwise(edges)]


def test_streamed_blocks_give_the_one_shot_file(tmp_path, monkeypatch):
    events = synthetic_events(np.random.default_rng(5), n=30_000)
    one_shot = tmp_path / "one_shot.h5"
    write_dsec_events(one_shot, events, T_OFFSET_US, chunk_events=1000)
    t = events.t_us
    burst = len(events) // 3 + 100  # inside the 500 events with one stamp
    ms_edge = int(np.searchsorted(t, (t[5000] // 1000 + 1) * 1000))  # first event of a millisecond
    gap = int(np.searchsorted(t, T_OFFSET_US + 220_000))  # first event after 20 empty ms
    rng = np.random.default_rng(0)
    splits = {
        "random": rng.integers(0, len(events), 40).tolist(),
        "edges": [0, 0, 1, 999, 1000, 1001, burst, burst, ms_edge, gap, len(events) - 1, len(events)],
        "chunk_aligned": list(range(0, len(events), 1000)),
    }
    # Small conversion steps, so that one block is also split inside append()
    monkeypatch.setattr(DsecEventWriter, "_SLICE_EVENTS", 1536)
    for label, cuts in splits.items():
        streamed = tmp_path / f"{label}.h5"
        with DsecEventWriter(streamed, T_OFFSET_US, chunk_events=1000) as writer:
            for block in _blocks(events, cuts):
                writer.append(block)
            assert writer.num_events == len(events)
        assert_same_files(one_shot, streamed)
        with DsecEventFile(streamed) as f:
            assert_same_events(f.read(0, 2**62), events)


def test_streamed_empty_recording_matches_one_shot(tmp_path):
    write_dsec_events(tmp_path / "a.h5", EventArray.empty(SENSOR_WH), T_OFFSET_US)
    with DsecEventWriter(tmp_path / "b.h5", T_OFFSET_US) as writer:
        writer.append(EventArray.empty(SENSOR_WH))
    assert_same_files(tmp_path / "a.h5", tmp_path / "b.h5")


def test_writer_rejects_blocks_out_of_order_and_keeps_no_file(tmp_path):
    events = synthetic_events(np.random.default_rng(3), n=2000)
    path = tmp_path / "events.h5"
    with pytest.raises(InputError, match=r"events\.h5: the block starts at \d+ µs, before the previous"):
        with DsecEventWriter(path, T_OFFSET_US) as writer:
            writer.append(events.slice_count(1000, 2000))
            writer.append(events.slice_count(0, 1000))
    assert list(tmp_path.iterdir()) == []
    # Equal stamps across a block boundary are in order
    with DsecEventWriter(path, T_OFFSET_US) as writer:
        writer.append(events.slice_count(0, len(events) // 3 + 10))
        writer.append(events.slice_count(len(events) // 3 + 10, len(events)))
    with DsecEventFile(path) as f:
        assert f.num_events == len(events)


def test_writer_abort_and_use_after_close(tmp_path):
    events = synthetic_events(np.random.default_rng(3), n=500)
    path = tmp_path / "events.h5"
    path.write_bytes(b"old")
    writer = DsecEventWriter(path, T_OFFSET_US)
    writer.append(events)
    writer.abort()
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["events.h5"]
    with pytest.raises(InputError, match="closed"):
        writer.append(events)
    writer = DsecEventWriter(path, T_OFFSET_US)
    writer.append(events)
    writer.close()
    writer.close()  # a no-op
    with pytest.raises(InputError, match="closed"):
        writer.append(events)
    with pytest.raises(InputError, match="takes an EventArray"):
        DsecEventWriter(tmp_path / "x.h5", T_OFFSET_US).append(events.t_us)
    with pytest.raises(InputError, match=r"folder .*missing does not exist"):
        DsecEventWriter(tmp_path / "missing" / "events.h5", T_OFFSET_US)
    with pytest.raises(InputError, match="chunk_events"):
        DsecEventWriter(tmp_path / "y.h5", T_OFFSET_US, chunk_events=0)


def test_blosc_plugin_error_on_read_says_import_hdf5plugin(written, monkeypatch):
    """h5py with the filter registered but its read failing as without hdf5plugin (HDF5 searching its
    plugin folder), for the messages of several HDF5 versions."""
    path, events = written
    messages = [
        "Can't synchronously read data (can't open directory (/usr/local/lib/plugin). Please verify its "
        "existence)",
        "Can't read data (can't open directory: /usr/local/hdf5/lib/plugin)",
        "Can't read data (required filter 'blosc' is not registered)",
    ]
    hint = r"`pip install hdf5plugin`.*`import hdf5plugin`"
    with DsecEventFile(path) as f:
        for message in messages:

            def fail(self, index, *args, message=message, **kwargs):
                raise OSError(message)

            with monkeypatch.context() as m:
                m.setattr(h5py.Dataset, "__getitem__", fail)
                with pytest.raises(
                    InputError, match=rf"events\.h5: cannot decompress '(ms_to_idx|events/t)'.*{hint}"
                ):
                    f.read(events.start_us, events.start_us + 200_000)
                with pytest.raises(InputError, match=r"events\.h5: cannot decompress 't_offset'"):
                    DsecEventFile(path)
        assert len(f.read(events.start_us, events.start_us + 200_000)) > 0


def test_truncated_written_file_at_several_lengths(written, tmp_path):
    path, _ = written
    data = path.read_bytes()
    for fraction in (0.05, 0.5, 0.99):
        cut = tmp_path / f"cut_{fraction}.h5"
        cut.write_bytes(data[: int(len(data) * fraction)])
        with pytest.raises(InputError, match=rf"cut_{fraction}\.h5.*truncated"):
            with DsecEventFile(cut) as f:
                f.read(0, 2**62)


def test_read_allocates_about_twice_the_window(tmp_path):
    """numpy memory of a read: the window itself (13 bytes/event) plus EventArray's sort check
    (8 bytes/event), not the uint32 -> int64 and 0/1 -> ±1 copies, nor anything of the whole file."""
    events = synthetic_events(np.random.default_rng(8), n=200_000, span_us=1_000_000)
    path = tmp_path / "events.h5"
    write_dsec_events(path, events, T_OFFSET_US, chunk_events=4096)
    with DsecEventFile(path) as f:
        for t0, t1 in [(0, 2**62), (events.start_us + 300_000, events.start_us + 500_000)]:
            f.read(t0, t1)  # warm-up
            tracemalloc.start()
            window = f.read(t0, t1)
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            own = sum(getattr(window, name).nbytes for name in ("t_us", "x", "y", "p"))
            assert len(window) > 30_000
            assert peak < 2.2 * own + 64 * 1024, (peak, own)
