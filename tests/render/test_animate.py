"""Recorded frames round-trip; animations have one frame per round; the render command works on a run."""

from __future__ import annotations

import imageio.v2 as imageio
import numpy as np
import pytest

from lmmcodrive.experiment.episode import run_episode
from lmmcodrive.experiment.frames import load_frames
from lmmcodrive.experiment.setup import build_scenario
from lmmcodrive.plan.planner import IndependentPlanner
from lmmcodrive.render.animate import write_animation
from lmmcodrive.render.bev import BEVConfig
from lmmcodrive.schedule import DistanceFirst
from tests.support import small_config
from tests.test_cli import lmmcodrive


def _recorded(tmp_path):
    config = small_config(episode={"time_cap": 12.0})
    sc = build_scenario(config)
    res = run_episode(sc, config, DistanceFirst(), IndependentPlanner(config.planner, config.vehicle), 1, record=True)
    res.frames.save(tmp_path / "frames.npz")
    return sc, res


def test_frames_round_trip(tmp_path):
    sc, res = _recorded(tmp_path)
    frames = res.frames.frames
    assert len(frames) == res.metrics["rounds"] + 1 and frames[0].time == 0.0
    assert (frames[0].status == 0).all() and len(frames[0].request_ids) == 4  # before the first dispatch
    loaded = load_frames(tmp_path / "frames.npz", sc.network)
    for a, b in zip(frames, loaded, strict=True):
        assert a.time == b.time and np.array_equal(a.x, b.x) and np.array_equal(a.status, b.status)
        assert np.array_equal(a.request_ids, b.request_ids) and np.allclose(a.request_xy, b.request_xy)
        assert np.array_equal(a.destination_xy, b.destination_xy, equal_nan=True)


def test_gif_and_mp4_have_one_frame_per_round(tmp_path):
    _, res = _recorded(tmp_path)
    frames = res.frames.frames
    cfg = BEVConfig(width=160, height=160, font_size=10)
    gif = write_animation(frames, tmp_path / "a.gif", cfg, fps=5)
    assert len(imageio.mimread(gif)) == len(frames)
    mp4 = write_animation(frames, tmp_path / "a.mp4", cfg, fps=5)
    reader = imageio.get_reader(mp4)
    assert reader.count_frames() == len(frames) and reader.get_data(0).shape == (160, 160, 3)


def test_gif_frames_keep_the_flat_colours_exact(tmp_path):
    """Every frame is mapped onto one palette that holds the renderer's named colours: a pixel painted in one of
    them reads back the same from the GIF, and the rest (labels' and lines' blends) stay close."""
    from PIL import Image

    from lmmcodrive.render.bev import COLOURS, BEVRenderer

    _, res = _recorded(tmp_path)
    frames = res.frames.frames
    cfg = BEVConfig(width=200, height=200, font_size=10)
    gif = Image.open(write_animation(frames, tmp_path / "a.gif", cfg, fps=5))
    flat = np.array(list(COLOURS.values()))
    for k in (0, len(frames) // 2, len(frames) - 1):
        want = BEVRenderer().render(frames[k], cfg)[0].astype(int)
        gif.seek(k)
        got = np.asarray(gif.convert("RGB")).astype(int)
        exact = (want[..., None, :] == flat).all(-1).any(-1)
        assert exact.mean() > 0.5 and np.array_equal(got[exact], want[exact])
        assert np.abs(got - want).max() <= 64


def test_render_command_on_a_run(tmp_path):
    out = lmmcodrive(
        "run",
        "--out",
        str(tmp_path),
        "--methods",
        "df",
        "--episodes",
        "1",
        "--vehicles",
        "3",
        "--duration",
        "10",
        "--time-cap",
        "25",
    )
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "bev_initial.png").is_file() and (tmp_path / "bev_round20.png").is_file()
    assert "V0:" in (tmp_path / "bev_round20.txt").read_text()
    # the Fig. 4 pair is the LMM scheduler's prompt: at t = 0 every vehicle is free and requests wait, so the
    # driving-distance table is there, with the template's task
    initial = (tmp_path / "bev_initial.txt").read_text()
    assert "Driving distance [m] from each free vehicle to each pending request" in initial
    assert '"assignments"' in initial and "template schedule/v1" in initial
    assert "add the paper's LMM rows with --methods" in out.stdout
    out = lmmcodrive("render", str(tmp_path), "--size", "200")
    assert out.returncode == 0, out.stderr
    assert len(imageio.mimread(tmp_path / "episodes" / "df-ep1" / "bev.gif")) == 26
    bad = lmmcodrive("render", str(tmp_path / "episodes"))
    assert bad.returncode == 2 and "not a run directory" in bad.stderr
    missing = lmmcodrive("render", str(tmp_path), "--episode", "fcfs-ep9")
    assert missing.returncode == 2 and "recorded: df-ep1" in missing.stderr


def test_gif_frames_stream_drops_and_identical_frames(tmp_path):
    """Frames encoded as they come, every other one left out when saved (each shown frame encoded again after its
    new predecessor), give the file that the shown frames encoded in one go give, and it decodes to every shown
    frame exactly: a delta frame's unchanged pixels are transparent over the frame before, and a frame equal to the
    one before is still a frame."""
    from PIL import Image

    from lmmcodrive.render.animate import TRANSPARENT, GifFrames

    rng = np.random.default_rng(3)
    colours = rng.integers(0, 256, (40, 3))
    palette = Image.new("P", (1, 1))
    palette.putpalette(colours.ravel().tolist())
    frames = [rng.integers(0, 40, (24, 32), dtype=np.uint8)]
    for k in range(1, 9):
        f = frames[-1].copy()
        if k != 4:  # frame 4 repeats frame 3
            r, c = rng.integers(0, 20), rng.integers(0, 28)
            f[r : r + 4, c : c + 4] = rng.integers(0, 40, (4, 4))
        frames.append(f)
    frames[6] = frames[4].copy()  # after dropping the odd frames, 6 repeats 4 (and 4 no longer repeats anything)

    streamed = GifFrames(palette, fps=5)
    for k, f in enumerate(frames):
        streamed.add(k, f, k - 1 if k else None)
    streamed.save(tmp_path / "streamed.gif", range(0, len(frames), 2))
    direct = GifFrames(palette, fps=5)
    for j, k in enumerate(range(0, len(frames), 2)):
        direct.add(k, frames[k], k - 2 if j else None)
    direct.save(tmp_path / "direct.gif", range(0, len(frames), 2))
    assert (tmp_path / "streamed.gif").read_bytes() == (tmp_path / "direct.gif").read_bytes()

    gif = Image.open(tmp_path / "streamed.gif")
    assert gif.n_frames == 5 and gif.info["duration"] == 200 and gif.info["loop"] == 0
    for j, k in enumerate(range(0, len(frames), 2)):
        gif.seek(j)
        assert np.array_equal(np.asarray(gif.convert("RGB")), colours[frames[k]])
    full = Image.new("P", (1, 1))  # a palette that reaches the transparent index, black only there
    full.putpalette([255, 255, 255] * TRANSPARENT + [0, 0, 0])
    with pytest.raises(ValueError, match="transparent index"):
        GifFrames(full, fps=5).indices(np.zeros((1, 1, 3), dtype=np.uint8))
