"""Videos (mjx_fable.render, `mjx-fable render`): frames replayed from a rollout's qpos trace, GIF and MP4
files with the right frame count, a clear error without a GL backend or with bad options."""

from pathlib import Path

import imageio.v2 as imageio
import mujoco
import numpy as np
import pytest

from mjx_fable import cli, config, render, robot
from mjx_fable.study import records

GENOME = Path(__file__).resolve().parents[1] / "benchmarks" / "evolve_default_cpu"
SIZE = "160x128"  # small frames: multiples of 16 (H.264 macro blocks)


def _walk(n=10):
    """A synthetic trace: the robot's standing pose slid 30 cm along x and turned, legs swinging."""
    m = robot.load_model()
    qpos = np.tile(m.key_qpos[0], (n, 1))
    qpos[:, 0] = np.linspace(0.0, 0.3, n)
    qpos[:, 7:] = 0.4 * np.sin(np.linspace(0, 3, n))[:, None]
    t = 0.1 * np.arange(1, n + 1)
    return {"qpos": qpos, "t": t, "xy": qpos[:, :2], "friction": np.where(t < 0.5, 1.0, 0.3)}


def _read(path: Path) -> np.ndarray:
    if path.suffix == ".gif":
        return np.stack([np.asarray(f)[..., :3] for f in imageio.mimread(path)])
    with imageio.get_reader(path, format="FFMPEG") as r:
        return np.stack([r.get_data(i) for i in range(r.count_frames())])


def test_frames_replay_the_trace():
    model = render.render_model(config.RobotConfig())
    assert model.nq == robot.load_model().nq  # the render model keeps the simulated layout
    video = render.frames(model, _walk(), "walk", (160, 128))
    assert video.shape == (10, 128, 160, 3) and video.dtype == np.uint8
    assert video.std() > 10  # not blank
    assert np.abs(video[0].astype(int) - video[-1].astype(int)).mean() > 2  # the scene changes
    bad = _walk()
    bad["qpos"][4:] = np.nan  # an exploded rollout: the frames up to the blow-up
    assert len(render.frames(model, bad, size=(160, 128))) == 4


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # ffmpeg started by subprocess (exec at once)
def test_render_cli_writes_gif_and_mp4_of_an_evaluated_rollout(tmp_path, capsys):
    for suffix, frames in ((".gif", 13), (".mp4", 25)):  # seconds x fps frames; a GIF every 2nd (12.5 fps)
        out = tmp_path / f"gait{suffix}"
        assert cli.main(["render", str(GENOME), "--seconds", "1", "--fps", "25", "--size", SIZE, "--out", str(out)]) == 0
        video = _read(out)
        assert video.shape[0] == frames and video.shape[1:3] == (128, 160), video.shape
        assert video.std() > 10 and np.abs(video[0].astype(int) - video[-1].astype(int)).mean() > 1
    assert "wrote" in capsys.readouterr().err
    # The torso moves during the rollout the frames replay (its trace, same evaluation as the video's).
    cfg = config.load(GENOME / "config.yaml", ["rollout.duration=1.0", "rollout.trace_every=4"])
    from mjx_fable import experiments, genome
    x, _ = experiments.load_genome(GENOME / "best_genome.json", genome.genome_spec(evolve_pid=True))
    trace, metrics = render.genome_trace(cfg, x, damping=0.15, noise=0.0, schedule=((0.0, 1.0),))
    assert trace["qpos"].shape == (25, 11) and np.linalg.norm(trace["xy"][-1] - trace["xy"][0]) > 0.005
    np.testing.assert_array_equal(trace["qpos"][:, :2], trace["xy"])


def test_a_gif_is_small_every_other_frame_in_one_64_colour_palette(tmp_path):
    model = render.render_model(config.RobotConfig())
    video = render.frames(model, _walk(20), "walk", (320, 240))
    info = render.write_video(tmp_path / "w.gif", video, 25.0)
    from PIL import Image

    with Image.open(info) as im:
        durations, colours = [], set()
        for i in range(im.n_frames):
            im.seek(i)
            durations.append(im.info["duration"])
            colours |= {c for _, c in im.convert("RGB").getcolors(maxcolors=1 << 16)}
    assert im.n_frames == 10 and durations == [80] * 10  # every 2nd of 20 frames at 25 fps: real time
    assert len(colours) <= render.GIF_COLORS
    naive = tmp_path / "naive.gif"  # every frame, imageio's default (a palette per frame)
    imageio.mimsave(naive, list(video), duration=40, loop=0)
    assert info.stat().st_size < naive.stat().st_size / 3, (info.stat().st_size, naive.stat().st_size)
    kept = video[::2].astype(int)
    assert np.abs(_read(info).astype(int) - kept).mean() < 6  # the palette keeps the picture


def test_an_unknown_mujoco_gl_is_one_line_naming_the_values_that_work(tmp_path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "MUJOCO_GL": "bogus"}
    p = subprocess.run([sys.executable, "-m", "mjx_fable.cli", "--no-cache", "render", str(GENOME), "--seconds", "0.2",
                        "--out", str(tmp_path / "v.gif")], env=env, capture_output=True, text=True, timeout=300)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert len(lines) == 1 and "MUJOCO_GL='bogus'" in lines[0], lines
    assert all(v in lines[0] for v in ("egl", "osmesa", "glfw"))
    assert not (tmp_path / "v.gif").exists()
    # Commands that do not render are not stopped by it.
    p = subprocess.run([sys.executable, "-c", "import mjx_fable, mujoco, os; print(mjx_fable.INVALID_MUJOCO_GL, "
                        "os.environ['MUJOCO_GL'], mujoco.MjModel.from_xml_string('<mujoco/>').nq)"],
                       env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and p.stdout.split() == ["bogus", "bogus", "0"], p.stderr[-2000:]


def test_a_saved_trace_replays_and_bad_options_are_named(tmp_path, capsys, monkeypatch):
    traces = tmp_path / "traces.npz"
    records.save_traces(traces, {"a": _walk(), "b": _walk(6)})
    assert cli.main(["render", str(traces), "--trace", "b", "--size", SIZE, "--out", str(tmp_path / "b.gif")]) == 0
    assert len(_read(tmp_path / "b.gif")) == 6
    bad = [
        ([str(traces)], "pick one of ['a', 'b']"),
        ([str(traces), "--trace", "c"], "'c' not in"),
        ([str(traces), "--out", str(tmp_path / "x.avi")], "must end in .mp4 or .gif"),
        ([str(traces), "--trace", "a", "--size", "100x"], "--size: expected WIDTHxHEIGHT"),
        ([str(GENOME), "--fps", "7"], "--fps: 7 is not 1 / (k x 0.01 s)"),
        ([str(GENOME), "--seconds", "0.005"], "--seconds: must be a whole number"),
        ([str(GENOME), "--seconds", "1", "--fps", "30"], "--fps: 30 is not"),
        ([str(GENOME), "--friction", "0:1,x"], "--friction: expected"),
        ([str(tmp_path / "nope")], "genome file not found"),
    ]
    for argv, message in bad:
        assert cli.main(["render", *argv, "--out", str(tmp_path / "v.gif")] if "--out" not in argv
                        else ["render", *argv]) == 2, argv
        assert message in capsys.readouterr().err, argv
    records.save_traces(tmp_path / "old.npz", {"a": {k: v for k, v in _walk().items() if k != "qpos"}})
    assert cli.main(["render", str(tmp_path / "old.npz"), "--out", str(tmp_path / "o.gif")]) == 2
    assert "cannot be replayed" in capsys.readouterr().err

    def no_gl(*a, **k):
        raise RuntimeError("eglInitialize failed")

    monkeypatch.setattr(mujoco, "Renderer", no_gl)
    assert cli.main(["render", str(traces), "--trace", "a", "--out", str(tmp_path / "n.gif")]) == 2
    err = capsys.readouterr().err
    assert "no OpenGL backend for rendering" in err and "MUJOCO_GL=egl" in err and "Traceback" not in err
    assert not (tmp_path / "n.gif").exists()
