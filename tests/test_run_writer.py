"""What a run shows and writes beside its metrics files (cuer_jax/run_writer.py): the progress
bar's text, the TensorBoard event files (read back here with a reader of their own, CRCs
included, and with TensorBoard's where it is installed) and the learning curve's legend.

The event files of a real run, and a full disk while writing them, are checked end to end in
tests/test_checkpoint.py (test_full_disk_stops_with_one_message_and_keeps_the_metrics).
"""

from __future__ import annotations

import io
import math
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from cuer_jax import config as C
from cuer_jax import results
from cuer_jax import run_writer as W

# ----------------------------------------------------------------------------- event files


def _crc32c_table() -> list[int]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1  # CRC-32C (Castagnoli), reflected
        table.append(c)
    return table


CRC32C_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for byte in data:
        crc = CRC32C_TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC: rotate right by 15, add a constant."""
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def read_events(path: Path) -> list:
    """The Event protos of one TFRecord file: each record is a little-endian uint64 length,
    its masked CRC-32C, the serialised event and the event's masked CRC-32C; every CRC must
    hold. A record cut short at the end (a write a full disk stopped) is left out, as
    TensorBoard leaves it."""
    from tensorboardX.proto.event_pb2 import Event

    data, events, off = path.read_bytes(), [], 0
    while off + 12 <= len(data):
        header = data[off:off + 8]
        (length,) = struct.unpack("<Q", header)
        assert struct.unpack("<I", data[off + 8:off + 12])[0] == masked_crc32c(header), off
        if off + 16 + length > len(data):
            break
        body = data[off + 12:off + 12 + length]
        assert struct.unpack("<I", data[off + 12 + length:off + 16 + length])[0] == \
            masked_crc32c(body), off
        events.append(Event.FromString(body))
        off += 16 + length
    return events


def visible_scalars(logdir: Path) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] as TensorBoard shows one run directory: its event files in name
    order, each SessionLog.START (a resumed run's purge_step) dropping the events read before
    it from its step on."""
    from tensorboardX.proto.event_pb2 import SessionLog

    shown: dict[str, list[tuple[int, float]]] = {}
    files = sorted(p for p in logdir.iterdir() if "tfevents" in p.name)
    assert files, logdir
    for path in files:
        events = read_events(path)
        assert events[0].file_version == "brain.Event:2", path
        for event in events:
            if event.session_log.status == SessionLog.START:
                shown = {tag: [(s, v) for s, v in points if s < event.step]
                         for tag, points in shown.items()}
            for value in event.summary.value:
                shown.setdefault(value.tag, []).append((event.step, value.simple_value))
    return shown


def row_scalars(rows: list[dict]) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(env_steps, float32 value)]: what TensorBoard should hold of metrics rows (their
    finite float fields)."""
    out: dict[str, list[tuple[int, float]]] = {}
    for row in rows:
        for key, value in row.items():
            if isinstance(value, float) and math.isfinite(value):
                out.setdefault(key, []).append((row["env_steps"], float(np.float32(value))))
    return out


def test_crc32c_reader_matches_the_standard_check_value() -> None:
    assert crc32c(b"123456789") == 0xE3069283  # RFC 3720's CRC-32C check value


# A killed run logged steps 250-1000 with a checkpoint at 500; its resumption logs 750, 1000.
KILLED = {250: {"loss/critic": 1.5, "q_mean": -3.25}, 500: {"loss/critic": 0.75, "q_mean": -2.0},
          750: {"loss/critic": 9.0, "q_mean": 9.0}, 1000: {"loss/critic": 9.0, "q_mean": 9.0}}
RESUMED = {750: {"loss/critic": 0.5, "q_mean": -1.5}, 1000: {"loss/critic": 0.25, "q_mean": -1.0}}
SHOWN = {"loss/critic": [(250, 1.5), (500, 0.75), (750, 0.5), (1000, 0.25)],
         "q_mean": [(250, -3.25), (500, -2.0), (750, -1.5), (1000, -1.0)]}


def write_killed_and_resumed(logdir: Path) -> list[Path]:
    killed = W.EventFile(logdir)
    for step, scalars in KILLED.items():
        killed.add_scalars(scalars, step)
    killed.close()
    resumed = W.EventFile(logdir, purge_step=501)  # RunWriter: the checkpoint's step + 1
    for step, scalars in RESUMED.items():
        resumed.add_scalars(scalars, step)
    resumed.close()
    return [killed.path, resumed.path]


def test_event_files_read_back_and_a_resume_hides_the_killed_runs_later_steps(
        tmp_path: Path) -> None:
    """Two files in one second, one process: distinct names, in the order written."""
    paths = write_killed_and_resumed(tmp_path / "seed0")
    assert paths[0] != paths[1] and sorted(paths) == paths
    assert [p.name.startswith("events.out.tfevents.") for p in paths] == [True, True]
    assert visible_scalars(tmp_path / "seed0") == SHOWN
    # The killed run's file still holds its steps 750 and 1000: the restart marker hides them.
    steps = [e.step for e in read_events(paths[0]) if e.summary.value]
    assert steps == [250, 250, 500, 500, 750, 750, 1000, 1000]


def test_tensorboard_reads_the_event_files(tmp_path: Path) -> None:
    """TensorBoard's own reader (the ``tensorboard`` extra), where installed."""
    accumulator = pytest.importorskip(
        "tensorboard.backend.event_processing.event_accumulator")
    write_killed_and_resumed(tmp_path / "seed0")
    acc = accumulator.EventAccumulator(str(tmp_path / "seed0"), size_guidance={"scalars": 0})
    acc.Reload()
    assert sorted(acc.Tags()["scalars"]) == sorted(SHOWN)
    for tag, points in SHOWN.items():
        assert [(e.step, e.value) for e in acc.Scalars(tag)] == points


# ----------------------------------------------------------------------------- progress bar

def test_progress_bar_shows_one_labelled_rate() -> None:
    assert W.bar_postfix(1234.4, 1, None) == "1,234 env-steps/s"
    assert W.bar_postfix(98765.4, 4, -150.34) == "98,765 env-steps/s (4 seeds), eval -150.3"
    assert W.bar_postfix(500.0, 6, None, "lanes") == "500 env-steps/s (6 lanes)"
    config = C.load(["progress=true"])
    out = io.StringIO()
    bar = W.progress_bar(config, 0, "pendulum / td3 / cuer", file=out)
    bar.set_postfix_str(W.bar_postfix(2468.0, 4, -150.34))
    bar.update(config.log_every)
    bar.close()
    last = out.getvalue().split("\r")[-1].strip()
    # env steps per seed done of total_steps, elapsed<remaining, then the one rate, labelled;
    # tqdm's own rate (per seed, smoothed, "step/s") is not shown
    assert re.fullmatch(r"pendulum / td3 / cuer:   8%\|.{10}\| 1000/12000 env steps "
                        r"\[\d\d:\d\d<\d\d:\d\d, 2,468 env-steps/s \(4 seeds\), "
                        r"eval -150\.3\]", last), last
    # Before the first chunk: what the wait is.
    first = out.getvalue().split("\r")[2]
    assert "compiling; updates every 1000 steps" in first


# ----------------------------------------------------------------------------- figures

def legends_over_axes(fig) -> list[str]:
    """The legends of ``fig`` (its own and its axes') whose box overlaps a visible axes' box,
    as drawn: such a legend covers part of the data area."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    legends = [*fig.legends, *(ax.get_legend() for ax in fig.axes if ax.get_legend())]
    boxes = [ax.get_window_extent(renderer) for ax in fig.axes if ax.get_visible()]
    return [", ".join(t.get_text() for t in legend.get_texts()) for legend in legends
            if any(legend.get_window_extent(renderer).overlaps(b) for b in boxes)]


def record_figures(monkeypatch: pytest.MonkeyPatch) -> list[tuple[list[str], list[str]]]:
    """From now on (until the test ends), each figure saved, as (its legend texts, those of
    its legends over an axes), checked as it is saved, before it is closed."""
    from matplotlib.figure import Figure

    seen: list = []
    save = Figure.savefig

    def checked(fig, *args, **kwargs):
        texts = [t.get_text() for legend in fig.legends for t in legend.get_texts()]
        texts += [t.get_text() for ax in fig.axes if ax.get_legend()
                  for t in ax.get_legend().get_texts()]
        seen.append((texts, legends_over_axes(fig)))
        return save(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", checked)
    return seen


def test_learning_curve_legend_is_off_the_axes_and_names_the_band(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    drawn_figures = record_figures(monkeypatch)
    steps = list(range(1000, 13000, 1000))
    returns = np.cumsum(np.random.default_rng(0).normal(size=(12, 6)), axis=0) * 50 - 1200
    W.plot_curve(tmp_path / "a.png", steps, returns[:, :1], "t")
    W.plot_curve(tmp_path / "b.png", steps, returns[:, :2], "t")
    W.plot_curve(tmp_path / "c.png", steps, returns, "t")
    W.plot_curve(tmp_path / "d.png", steps, returns, "t",
                 [("initial_quota=64", slice(0, 3)), ("initial_quota=256", slice(3, 6))])
    assert [texts for texts, _ in drawn_figures] == [
        ["mean over 1 seed"], ["mean over 2 seeds, band: min..max"],
        ["mean over 6 seeds, band: 95% t-interval"],
        ["initial_quota=64", "initial_quota=256"]]
    assert [over for _, over in drawn_figures] == [[], [], [], []]
    assert all((tmp_path / f"{n}.png").stat().st_size > 1000 for n in "abcd")


def test_seed_band_is_min_max_below_five_seeds_and_the_t_interval_from_five() -> None:
    from scipy import stats

    two = np.array([[0.0, 1.0], [4.0, np.nan], [2.0, 3.0]])  # [points, seeds]
    mean, low, high, name = results.seed_band(two, axis=1)
    np.testing.assert_allclose(mean, [0.5, 4.0, 2.5])
    np.testing.assert_allclose(low, [0.0, 4.0, 2.0])
    np.testing.assert_allclose(high, [1.0, 4.0, 3.0])
    assert name == "min..max"
    five = np.arange(10.0).reshape(5, 2)  # [seeds, points]
    mean, low, high, name = results.seed_band(five)
    half = stats.t.ppf(0.975, 4) * stats.sem(five, axis=0)
    np.testing.assert_allclose(high - mean, half)
    np.testing.assert_allclose(mean - low, half)
    assert name == "95% t-interval"
    mean, low, high, name = results.seed_band(np.ones((1, 3)))
    assert name == "" and (low == mean).all() and (high == mean).all()
