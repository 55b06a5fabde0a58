"""Videos of a gait: MuJoCo's offscreen `Renderer` replaying a rollout's decimated `qpos` trace.

The frames are the evaluated rollout itself (`rollout.Trace.qpos`, recorded every `trace_every` control
steps), not a re-simulation: the video shows exactly what was scored, at one frame per trace record,
so a trace every k control periods of dt plays in real time at 1 / (k dt) frames per second. Each
frame is set by `mj_kinematics` from the recorded positions; a camera tracks the torso; the overlay
(PIL) gives the time, the distance from the start and the ground friction in force.

Headless: `MUJOCO_GL=egl` (set by `mjx_fable` on Linux without a display, unless already set) renders
through EGL on the GPU machine and through Mesa's EGL on a CPU machine; `osmesa` also works where Mesa's
OSMesa is installed, `glfw` on a machine with a display. Without any GL backend, or with a MUJOCO_GL that
MuJoCo does not know (mjx_fable imports MuJoCo without GL then, so that every other command works),
`RenderError` says so instead of a crash. `.mp4` (H.264) is written through imageio-ffmpeg's bundled
ffmpeg, every frame; `.gif` with Pillow, small: at most GIF_MAX_FPS frames
per second (every k-th frame, played in real time) in one GIF_COLORS-colour palette shared by all
frames, without dithering (a 2 s clip at 640x480: 2.79 MB with every frame in per-frame palettes,
0.22 MB so).
"""

from __future__ import annotations

import errno
import math
import os
import warnings
from pathlib import Path

import imageio.v2 as imageio
import imageio_ffmpeg
import jax
import mujoco
import numpy as np
from PIL import Image, ImageDraw, ImageFont

import mjx_fable
from mjx_fable import config as config_lib
from mjx_fable import files, genome, memory, physics, robot, rollout
from mjx_fable import problem as problem_lib

VIDEO_SUFFIXES = (".mp4", ".gif")
DEFAULT_SIZE = (640, 480)  # width, height: multiples of 16, as H.264 encoders want
MAX_SIZE = 4096  # px, the widest and tallest frame (4K video; GL's offscreen buffers go no further everywhere)
GIF_MAX_FPS = 12.5  # a GIF keeps every k-th frame, the smallest k that gets at most this rate
GIF_COLORS = 64  # one palette for the whole GIF (32 shifts the torso's orange visibly)
GL_BACKENDS = ("egl", "osmesa", "glfw")  # the MUJOCO_GL values for Linux: headless EGL, headless OSMesa, a display


class RenderError(config_lib.ConfigError):
    """Rendering cannot happen here (no GL backend, bad size, bad trace); the message says why (the CLI
    prints it on one line, exit status 2, like every input error)."""


def frame_rate(control_period: float, trace_every: int) -> float:
    """Frames per second of a real-time replay of a trace recorded every `trace_every` control periods."""
    return 1.0 / (control_period * trace_every)


def trace_every_for(fps: float, control_period: float, steps: int) -> int:
    """The trace decimation that plays at `fps` in real time, checked to divide the rollout's steps."""
    if not fps > 0:
        raise RenderError(f"--fps: must be > 0, got {fps}")
    k = max(1, int(round(1.0 / (fps * control_period))))
    if abs(frame_rate(control_period, k) - fps) > 1e-6 * fps:
        rates = sorted({round(frame_rate(control_period, j), 3) for j in range(1, 11)}, reverse=True)
        raise RenderError(f"--fps: {fps:g} is not 1 / (k x {control_period:g} s) for a whole k; try one of {rates}")
    if steps % k:
        raise RenderError(f"--seconds: {steps} control steps are not a multiple of the {k} steps per frame at {fps:g} fps")
    return k


def render_model(robot_cfg) -> mujoco.MjModel:
    """The robot of `robot_cfg` with a 20 cm checker floor, so that the walk is visible under a camera
    that follows the torso. Only the floor's look changes: bodies, joints and qpos layout are the
    simulated model's (checked by the caller's nq)."""
    spec = robot.load_spec(robot_cfg)
    spec.add_texture(name="floor_grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     rgb1=[0.55, 0.62, 0.70], rgb2=[0.45, 0.52, 0.60], width=256, height=256,
                     mark=mujoco.mjtMark.mjMARK_EDGE, markrgb=[0.85, 0.88, 0.92])
    mat = spec.add_material(name="floor_grid", texrepeat=[5.0, 5.0], texuniform=True, reflectance=0.05)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "floor_grid"
    floor = spec.geom("floor")
    floor.material = "floor_grid"
    floor.rgba = [1.0, 1.0, 1.0, 1.0]
    return spec.compile()


def check_gl() -> None:
    """RenderError when MUJOCO_GL held a value MuJoCo does not accept at import (mjx_fable then imported it
    without GL; `mjx_fable.INVALID_MUJOCO_GL`): a command that renders fails at once, naming the variable
    and the values that work, before it evaluates anything."""
    if mjx_fable.INVALID_MUJOCO_GL is not None:
        raise RenderError(f"MUJOCO_GL={mjx_fable.INVALID_MUJOCO_GL!r} is not a GL backend MuJoCo knows; set MUJOCO_GL to "
                          "egl (headless, libEGL: Mesa or the NVIDIA driver), osmesa (headless, libOSMesa) or glfw "
                          "(a display), or unset it")


def _check_size(w: int, h: int) -> None:
    if w % 2 or h % 2 or not (16 <= w <= MAX_SIZE and 16 <= h <= MAX_SIZE):
        raise RenderError(f"--size: width and height must be even and lie in [16, {MAX_SIZE}], got {w}x{h}")


def _renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    _check_size(width, height)
    check_gl()
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as e:  # no display, no EGL/OSMesa library, no device: MuJoCo raises several kinds
        gl = os.environ.get("MUJOCO_GL", "(unset)")
        raise RenderError(
            f"no OpenGL backend for rendering (MUJOCO_GL={gl}): {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}. "
            "Headless machines need MUJOCO_GL=egl with libEGL (Mesa or the NVIDIA driver) or MUJOCO_GL=osmesa "
            "with libOSMesa; set it before Python starts"
        ) from None


def _camera(model: mujoco.MjModel) -> mujoco.MjvCamera:
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    cam.distance = 0.75
    cam.elevation = -20.0
    cam.azimuth = 135.0
    return cam


def _overlay(img: np.ndarray, lines: list[str]) -> np.ndarray:
    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    size = max(11, img.shape[0] // 30)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: a fixed bitmap font
        font = ImageFont.load_default()
    pad = size // 3
    width = max(draw.textlength(t, font=font) for t in lines)
    draw.rectangle([0, 0, int(width) + 3 * pad, len(lines) * (size + pad) + 2 * pad], fill=(0, 0, 0))
    for i, text in enumerate(lines):
        draw.text((pad * 1.5, pad + i * (size + pad)), text, fill=(255, 255, 255), font=font)
    return np.asarray(im)


def frames(model: mujoco.MjModel, trace: dict, title: str = "", size: tuple[int, int] = DEFAULT_SIZE) -> np.ndarray:
    """RGB frames (N, height, width, 3) uint8 of one rollout's trace: a mapping with `qpos` (N, nq), and
    optionally `t` (N,) s, `xy` (N, 2) m and `friction` (N,) for the overlay."""
    qpos = np.asarray(trace.get("qpos") if hasattr(trace, "get") else None)
    if qpos is None or qpos.ndim != 2 or qpos.shape[1] != model.nq or qpos.shape[0] == 0:
        shape = None if qpos is None else qpos.shape
        raise RenderError(f"trace: needs qpos of shape (N > 0, {model.nq}), got {shape} (a trace written before "
                          "qpos was recorded cannot be replayed; evaluate again)")
    if not np.all(np.isfinite(qpos)):
        bad = int(np.argmax(~np.all(np.isfinite(qpos), axis=1)))
        qpos = qpos[:bad]  # an exploded rollout: the frames up to the blow-up
        if not len(qpos):
            raise RenderError("trace: qpos is not finite from the first record on (an invalid rollout)")
    n = len(qpos)
    t = np.asarray(trace.get("t", np.arange(1, n + 1)))[:n]
    xy = np.asarray(trace.get("xy", qpos[:, :2]))[:n]
    mu = trace.get("friction")
    mu = None if mu is None else np.asarray(mu)[:n]
    width, height = size
    renderer = _renderer(model, width, height)
    data = mujoco.MjData(model)
    cam = _camera(model)
    out = np.empty((n, height, width, 3), np.uint8)
    try:
        for i in range(n):
            data.qpos[:] = qpos[i]
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            renderer.update_scene(data, cam)
            lines = ([title] if title else []) + [
                f"t {t[i]:6.2f} s   distance {np.linalg.norm(xy[i] - xy[0]):5.2f} m"
                + ("" if mu is None else f"   friction {mu[i]:.2f}")
            ]
            out[i] = _overlay(renderer.render(), lines)
    finally:
        renderer.close()
    return out


def gif_step(fps: float) -> int:
    """Every how many frames a GIF keeps one: the smallest k with fps / k <= GIF_MAX_FPS."""
    return max(1, math.ceil(fps / GIF_MAX_FPS - 1e-9))


def _gif(path: Path, video: np.ndarray, fps: float) -> None:
    """A small GIF: every gif_step(fps)-th frame, played in real time, quantized without dithering to one
    GIF_COLORS-colour palette taken from up to 8 frames spread over the clip."""
    kept = video[:: gif_step(fps)]
    sample = np.concatenate(list(kept[:: max(1, len(kept) // 8)]), axis=0)
    palette = Image.fromarray(sample).quantize(colors=GIF_COLORS, method=Image.Quantize.MEDIANCUT)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in kept]
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:], loop=0,
                   duration=1000.0 * gif_step(fps) / fps)  # ms per frame


def _disk_full(folder: Path) -> bool:
    try:
        st = os.statvfs(folder)
    except OSError:
        return False
    return st.f_bavail * st.f_frsize < 1_000_000  # (less than 1 MB left: what a failed encoder ran into)


def _encode(tmp: Path, video: np.ndarray, fps: float) -> None:
    """Frames into `tmp`: a GIF with Pillow, an MP4 with imageio-ffmpeg (its ffmpeg quiet: a failure is
    found by the read-back in write_video and told in one line)."""
    with warnings.catch_warnings():
        # imageio-ffmpeg starts ffmpeg with subprocess, which execs at once in the child: JAX's
        # warning about forking a multithreaded process does not apply to it.
        warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
        if tmp.suffix.lower() == ".gif":
            _gif(tmp, video, fps)
        else:
            with imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264", pixelformat="yuv420p",
                                    macro_block_size=16, quality=7, ffmpeg_log_level="quiet") as w:
                for f in video:
                    w.append_data(f)
    with open(tmp, "rb+") as f:  # on the disk before it takes the name (a delayed full disk surfaces here)
        os.fsync(f.fileno())


def _frames_in(path: Path) -> int:
    """How many frames a written video holds, read back (ffmpeg decodes the MP4; Pillow counts a GIF's)."""
    if path.suffix.lower() == ".gif":
        with Image.open(path) as im:
            return int(getattr(im, "n_frames", 1))
    return int(imageio_ffmpeg.count_frames_and_secs(str(path))[0])


def write_video(path: str | Path, video: np.ndarray, fps: float) -> Path:
    """Write frames as .mp4 (H.264, yuv420p, every frame) or .gif (small: see the module docstring),
    atomically: into a temporary file beside `path`, fsynced and read back (every frame there), and only
    then renamed onto it. An encoder that fails (ffmpeg does not say so: it exits and leaves a cut file,
    e.g. on a full disk) leaves the previous file untouched and raises files.FileError naming the file
    (not RenderError: a stage that writes videos fails, it is not skipped)."""
    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise RenderError(f"--out: {path} must end in {' or '.join(VIDEO_SUFFIXES)}")
    files.check_writable(path.parent)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    want = len(video[:: gif_step(fps)]) if path.suffix.lower() == ".gif" else len(video)
    try:
        try:
            _encode(tmp, video, fps)
            got = _frames_in(tmp)
        except OSError as e:
            if e.errno is None:  # imageio-ffmpeg's own IOError: ffmpeg stopped reading its frames (it failed)
                got = -1
            else:  # Pillow's or fsync's full disk, a folder that went away
                why = files.why(e) + ("; the disk is full" if e.errno == errno.ENOSPC else "")
                raise files.FileError(f"cannot write {path}: {why} (the previous version, if any, is unchanged)") from None
        except RuntimeError:  # imageio-ffmpeg cannot read back a cut MP4
            got = -1
        if got != want:
            why = "No space left on device; the disk is full" if _disk_full(path.parent) else \
                f"{max(got, 0)} of its {want} frames read back"
            raise files.FileError(f"cannot write {path}: the video encoder failed ({why}); the previous version, if "
                                  "any, is unchanged")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def render_trace(model: mujoco.MjModel, trace: dict, out: str | Path, fps: float, title: str = "",
                 size: tuple[int, int] = DEFAULT_SIZE) -> dict:
    """frames + write_video; returns {file, frames, fps, seconds, bytes} of the file written (a GIF keeps
    every gif_step(fps)-th frame)."""
    video = frames(model, trace, title, size)
    path = write_video(out, video, fps)
    step = gif_step(fps) if path.suffix.lower() == ".gif" else 1
    n = len(video[::step])
    return {"file": str(path), "frames": int(n), "fps": fps / step, "seconds": n * step / fps,
            "bytes": path.stat().st_size}


def parse_size(text: str) -> tuple[int, int]:
    """`WIDTHxHEIGHT` -> (width, height): even (H.264's chroma) and in [16, MAX_SIZE], checked before any
    rollout or renderer is built."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise RenderError(f"--size: expected WIDTHxHEIGHT, e.g. 640x480, got {text!r}") from None
    _check_size(w, h)
    return w, h


def check_out(path: Path, force: bool = False) -> Path:
    """The video file of `--out`, checked before any work: .mp4 or .gif, not a folder, not a file of a run
    or study without `force`, its folder writable."""
    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise RenderError(f"--out: {path} must end in {' or '.join(VIDEO_SUFFIXES)}")
    return files.check_output_file(path, "--out", force)


def rollout_steps(seconds: float, control_period: float) -> int:
    """Control steps of an evaluated rollout of `seconds` (`--seconds`): finite, at most
    rollout.MAX_DURATION, a whole number (>= 2) of control periods."""
    if not (math.isfinite(seconds) and 0 < seconds <= rollout.MAX_DURATION):
        raise RenderError(f"--seconds: must lie in (0, {rollout.MAX_DURATION:g}] (rollout.MAX_DURATION), got {seconds:g}")
    steps = int(round(seconds / control_period))
    if steps < 2 or abs(steps * control_period - seconds) > 1e-9 * max(1.0, seconds):
        raise RenderError(f"--seconds: must be a whole number (>= 2) of control periods ({control_period:g} s), "
                          f"got {seconds:g}")
    return steps


def check_robot(damping: float, noise: float) -> None:
    """`--damping` and `--noise` within the bounds evaluate and the study accept (NaN is refused too)."""
    if not 0.0 <= damping <= robot.MAX_DAMPING:
        raise RenderError(f"--damping: must lie in [0, {robot.MAX_DAMPING:g}] N m s/rad, got {damping:g}")
    if not 0.0 <= noise <= 1.0:
        raise RenderError(f"--noise: must lie in [0, 1] (a fraction of the signal), got {noise:g}")


def check_schedule(schedule, seconds: float) -> None:
    """Every switch of a friction schedule must happen inside the rollout: a switch at or after its end
    (t >= seconds) would never act."""
    late = [t for t, _ in schedule if t >= seconds]
    if late:
        raise RenderError(f"--friction: the switch at {late[0]:g} s lies at or past the rollout's end (--seconds "
                          f"{seconds:g}); it would never happen")


def check_frames_memory(n_frames: int, size: tuple[int, int]) -> None:
    """RenderError unless the video's frames (held in memory before encoding: n x height x width x 3 bytes)
    fit in the host's free memory; checked before the rollout."""
    need = int(n_frames) * size[0] * size[1] * 3
    free = memory.available_bytes(on_host=True)
    if need > free:
        raise RenderError(f"--size: {n_frames:,} frames at {size[0]}x{size[1]} need about {memory.size(need)} of memory, "
                          f"more than the {memory.size(free)} free on the host; lower --size, --seconds or --fps")


def parse_friction(text: str) -> tuple[tuple[float, float], ...]:
    """`0.5` (constant) or `0:1,50:0,100:0.5` (time s : coefficient, ...) -> a friction schedule."""
    items = text.split(",")
    empty = [i for i, x in enumerate(items) if not x.strip()]
    if empty:
        raise RenderError(f"--friction: item {empty[0] + 1} of {text!r} is empty")
    try:
        if ":" not in text:
            return ((0.0, float(text)),)
        return tuple((float(t), float(mu)) for t, mu in (item.split(":") for item in items))
    except ValueError:
        raise RenderError(f"--friction: expected a coefficient or t:mu,t:mu,..., got {text!r}") from None


def genome_trace(cfg, x: np.ndarray, *, damping: float, noise: float, schedule, seed: int = 0):
    """One rollout of genome `x` (physical, in cfg's genome layout) under `cfg` (whose rollout section
    sets duration and trace_every) on one robot and friction schedule: (trace dict, metrics dict)."""
    try:
        variant = robot.make_variant(damping, noise, schedule)
        robot.check_cone_friction(cfg.robot.cone, [mu for _, mu in schedule], "--friction")
    except ValueError as e:
        raise config_lib.ConfigError(str(e)) from None
    gspec = genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid)
    m, spec = problem_lib.rollout_spec(cfg, 1)
    params = jax.tree.map(lambda a: a[None], problem_lib.physical_to_params(cfg, gspec, np.asarray(x, np.float32)))
    variants = robot.stack_variants([variant])
    with physics.device(spec.backend):
        metrics, trace = rollout.make_evaluate_flat(spec)(
            *physics.to_device(spec.backend, (physics.put_model(m), variants, params)), jax.random.key(seed)[None])
    trace = {k: np.asarray(v)[0] for k, v in trace._asdict().items()}
    metrics = {k: np.asarray(v)[0].tolist() for k, v in metrics._asdict().items()}
    return trace, metrics
