"""`mjx-fable render`: a video of a gait, evaluated now or replayed from a study's traces
(mjx_fable.render)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mjx_fable import config as config_lib

from mjx_fable import study_config
from mjx_fable import experiments, genome, render, runfolder
from mjx_fable.cli import common
from mjx_fable.study import reproduce

def cmd_render(args) -> int:
    """`mjx-fable render SOURCE`: a video of a gait. SOURCE is a run folder or best_genome.json (the genome
    is evaluated now, with the trace the video replays) or a traces.npz of `reproduce` (replayed)."""
    render.check_gl()  # an unknown MUJOCO_GL: one line now, not after the evaluation
    console = common.console()
    source = Path(args.source)
    size = render.parse_size(args.size)
    out = render.check_out(Path(args.out), args.force)
    if source.suffix == ".npz":
        traces = reproduce.load_traces(source)
        if args.trace is None and len(traces) != 1:
            raise config_lib.ConfigError(f"--trace: {source} holds {len(traces)} traces; pick one of {sorted(traces)}")
        name = args.trace if args.trace is not None else next(iter(traces))
        if name not in traces:
            raise config_lib.ConfigError(f"--trace: {name!r} not in {source}; it holds {sorted(traces)}")
        trace = traces[name]
        study_file = source.parent.parent / reproduce.STUDY_FILE
        cfg = (study_config.load_study(study_file, scale=study_config.study_scale(study_file)).sweep.arms[0][1]
               if study_file.is_file() else config_lib.load(args.config, args.overrides))
        t = np.asarray(trace.get("t", []))
        if t.size < 2:
            raise config_lib.ConfigError(f"--trace: {name!r} in {source} has fewer than 2 records")
        render.check_frames_memory(t.size, size)
        fps = 1.0 / float(t[1] - t[0])
        title = name
    else:
        genome_path = runfolder.genome_file(source)
        saved = genome_path.parent / "config.yaml"
        base = args.config if args.config is not None else (saved if saved.is_file() else None)
        cfg0 = config_lib.load(base, args.overrides)
        dt = cfg0.robot.control_period
        # Every option is checked here, before the rollout (which compiles for a minute).
        steps = render.rollout_steps(args.seconds, dt)
        k = render.trace_every_for(args.fps, dt, steps)
        render.check_robot(args.damping, args.noise)
        schedule = render.parse_friction(args.friction)
        render.check_schedule(schedule, args.seconds)
        render.check_frames_memory(steps // k, size)
        extra = [f"rollout.duration={args.seconds!r}", f"rollout.trace_every={k}", "rollout.window_start=0.0",
                 "rollout.window_end=null", "rollout.rmse_window_start=null"]
        if args.controller:
            extra.append(f"rollout.controller={args.controller}")
        cfg = config_lib.load(base, [*args.overrides, *extra])
        x, record = experiments.load_genome(genome_path, genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid), args.run)
        console.print(f"[bold]mjx-fable render[/] {genome_path} (run {record.get('run')}, {cfg.rollout.controller}): "
                      f"{args.seconds:g} s, damping {args.damping:g}, noise {args.noise:g}, friction {args.friction} -> {out}")
        trace, metrics = render.genome_trace(cfg, x, damping=args.damping, noise=args.noise, schedule=schedule, seed=args.seed)
        fps = render.frame_rate(dt, k)
        title = f"{genome_path.parent.name} ({cfg.rollout.controller})"
        console.print(f"rollout: distance {metrics['distance']:.3f} m, rmse {metrics['rmse']:.3f} rad"
                      + (", invalid (the video stops at the blow-up)" if metrics["invalid"] else ""))
    info = render.render_trace(render.render_model(cfg.robot), trace, out, fps, title, size)
    console.print(f"wrote {info['file']}: {info['frames']} frames at {info['fps']:g} fps ({info['seconds']:.1f} s, "
                  f"{info['bytes'] / 1e6:.2f} MB)", highlight=False)
    return 0
