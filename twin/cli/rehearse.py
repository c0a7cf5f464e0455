"""``pcnl-twin rehearse``: pure-sim rehearsal with a simulated trainee (no hardware).

For each stone it runs one trial without and one with haptic guidance, every
command checked by the safety gate, and prints the six criteria of the
paper's section 4.5 for both. Writes ``summary.json`` and ``rehearsal.png``
(the tip paths over the phantom) to ``--out``, and records the session into
``--sessions-dir`` (``sessions/<UTC date-time>-rehearsal/``; ``--no-record`` not to):
the recording is the one log, its per-trial CSVs are an export of it
(``pcnl-twin export FILE.mcap --csv DIR``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from haptics.baked import BakedField
    from twin.recording.writer import SessionRecorder
    from twin.rehearsal import RehearsalResult
    from twin.scene import Scene


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", type=Path, default=None, help="scene file (default assets/scene.toml)")
    p.add_argument("--stone", action="append", default=None, help="stone to reach (repeatable; default: every stone)")
    p.add_argument(
        "--mode",
        choices=("both", "haptics", "none"),
        default="both",
        help="trials with haptic guidance, without, or both",
    )
    p.add_argument("--rate-hz", type=float, default=500.0, help="loop rate on simulated time")
    p.add_argument("--seed", type=int, default=1, help="the first simulated trainee's seed")
    p.add_argument(
        "--trainees", type=int, default=1, help="simulated trainees (seeds seed, seed+1, ...); each does every trial"
    )
    p.add_argument(
        "--scale",
        type=float,
        default=1.0,
        help="follow mode's motion scale, tip metres per grip metre, 0.1 to 2 (default %(default)s); "
        "the simulated trainee moves its hand by 1/scale for the motion it means",
    )
    p.add_argument(
        "--clutch-button",
        choices=("PLUS", "FORWARD", "MINUS"),
        default="FORWARD",
        help="the Falcon button that clutches (as twin-node's; default %(default)s); recorded with the session: "
        "the simulated trainee never clutches",
    )
    p.add_argument("--out", type=Path, default=Path("out/rehearsal"), help="output directory (summary and figure)")
    p.add_argument(
        "--sessions-dir",
        type=Path,
        default=Path("sessions"),
        help="record the session into DIR/<UTC date-time>-rehearsal/ (default sessions)",
    )
    p.add_argument(
        "--no-record", action="store_true", help="do not record the session (then there is nothing to export)"
    )
    from twin.cli.view import add_view_arguments  # --view, --view-port, --gui

    add_view_arguments(p)


def _plot(path: Path, scene: Scene, results: Sequence[RehearsalResult]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5))
    kid = scene.kidney.mesh.vertices
    for ax, (i, j, names) in zip(axes, ((0, 2, ("x (mm)", "z (mm)")), (1, 2, ("y (mm)", "z (mm)"))), strict=True):
        ax.scatter(kid[:, i] * 1e3, kid[:, j] * 1e3, s=1, c="0.85", label="kidney (vertices)")
        for k, nogo in enumerate(scene.nogo.values()):
            v = nogo.mesh.vertices
            ax.scatter(
                v[:, i] * 1e3, v[:, j] * 1e3, s=1, c="tab:red", alpha=0.25, label="no-go structures" if k == 0 else None
            )
        for r in results:
            style = "-" if r.haptics else "--"
            ax.plot(
                r.tip_m[:, i] * 1e3,
                r.tip_m[:, j] * 1e3,
                style,
                linewidth=1.2,
                label=f"{r.stone} {'haptics' if r.haptics else 'no haptics'}",
            )
        for c in scene.stone_centers.values():
            ax.plot(c[i] * 1e3, c[j] * 1e3, "g*", markersize=12)
        pc = scene.port.center_m
        ax.plot(pc[i] * 1e3, pc[j] * 1e3, "ks", markersize=8)
        ax.set_xlabel(names[0])
        ax.set_ylabel(names[1])
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=6, loc="lower right", markerscale=4)
    fig.suptitle("Pure-sim rehearsal: twin tool-tip paths (port = black square, stones = green stars)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


#: The criteria as the paper's Table 3 shows them: (label, attribute, factor to its unit).
_TABLE3 = (
    ("t_tot (s)", "t_tot_s", 1.0),
    ("path length (mm)", "path_length_m", 1e3),
    ("mean velocity (mm/s)", "mean_velocity_m_s", 1e3),
    ("mean acceleration (mm/s^2)", "mean_acceleration_m_s2", 1e3),
    ("mean deviation (mm)", "mean_deviation_m", 1e3),
    ("targeting accuracy (mm)", "targeting_accuracy_m", 1e3),
)


def print_table3(results: Sequence[RehearsalResult]) -> None:
    """Mean +- std of each criterion over the trials, without and with haptics (cf. Table 3)."""
    groups = [(name, [r for r in results if r.haptics is h]) for name, h in (("no haptics", False), ("haptics", True))]
    groups = [(name, rs) for name, rs in groups if rs]
    print("\ncriterion                     " + "".join(f"{f'{name} (n={len(rs)})':>24s}" for name, rs in groups))
    for label, attr, k in _TABLE3:
        cells = []
        for _, rs in groups:
            v = np.array([getattr(r.score, attr) for r in rs]) * k
            cells.append(f"{v.mean():10.2f} +- {v.std():7.2f}   ")
        print(f"{label:30s}" + "".join(f"{c:>24s}" for c in cells))
    for name, rs in groups:
        reached = sum(r.score.reached_goal for r in rs)
        print(f"{name}: {reached}/{len(rs)} trials reached the stone (within 2 mm)")


def _print_trial(tag: str, r: RehearsalResult) -> None:
    print(f"\n{tag}: {r.score.table_mm()}")
    angle = f"{r.min_surface_angle_deg:.1f} deg" if r.min_surface_angle_deg is not None else "n/a"
    print(
        f"  gate: {r.approved} approved, {r.rejected} rejected {r.reject_codes or ''}, "
        f"median check {r.gate_median_us:.0f} us; max rcm drift {r.max_rcm_drift_m * 1e3:.4f} mm; "
        f"min surface angle {angle}; max force {np.linalg.norm(r.force_n, axis=1).max():.2f} N; "
        f"{r.t_s[-1]:.1f} s simulated in {r.wall_time_s:.1f} s"
    )
    if r.observer_errors:
        print(f"  {r.observer_errors} tick observer error(s); the first: {r.observer_error}", file=sys.stderr)


def _field_id(baked_fields: Mapping[str, BakedField]) -> str | None:
    """The fields that guided the trials, as ``stone=<field file>`` pairs (None without haptics)."""
    if not baked_fields:
        return None
    return ";".join(
        f"{stone}={Path(getattr(b, 'cache_path', '') or 'in-memory').name}" for stone, b in baked_fields.items()
    )


def run(args: argparse.Namespace) -> int:
    from haptics.defaults import default_field
    from twin.cli.progress import ProgressBar
    from twin.gate import SafetyGate
    from twin.observe import TickObserver
    from twin.recording.writer import RecordingError, SessionRecorder
    from twin.rehearsal import run_rehearsal, trial_name
    from twin.scene import SceneError, load_scene
    from twin.teleop import FollowConfig, FollowError
    from twin.trainee import TraineeParams
    from twin.world import TwinWorld

    try:
        follow = FollowConfig(scale=args.scale)
        scene = load_scene(args.scene)
    except (SceneError, FollowError) as exc:
        print(f"pcnl-twin rehearse: {exc}", file=sys.stderr)
        return 2
    stones = args.stone or sorted(scene.stone_centers)
    unknown = [s for s in stones if s not in scene.stone_centers]
    if unknown:
        print(
            f"pcnl-twin rehearse: unknown stone(s) {unknown}; the scene has {sorted(scene.stone_centers)}",
            file=sys.stderr,
        )
        return 2
    if args.trainees < 1:
        print(f"pcnl-twin rehearse: --trainees must be at least 1, got {args.trainees}", file=sys.stderr)
        return 2
    modes = {"both": (False, True), "haptics": (True,), "none": (False,)}[args.mode]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    from twin.cli.view import gui_problem, hold_viewer, open_viewer
    from twin.viewer import ViewerError

    try:
        if gui_problem(args):
            raise ViewerError(gui_problem(args))
        viewer = open_viewer(args, scene, "rehearsal", stone=stones[0])
    except ViewerError as exc:
        print(f"pcnl-twin rehearse: {exc}", file=sys.stderr)
        return 2
    print(f"scene {scene.name}: port at {np.round(scene.port.center_m * 1e3, 1)} mm, stones {stones}")
    gate = SafetyGate(scene)
    observers: list[TickObserver] = [] if viewer is None else [viewer.observe]
    results: list[RehearsalResult] = []
    stats = None
    with TwinWorld(scene, gui=args.gui) as world:
        baked_fields: dict[str, BakedField] = {}
        if True in modes:
            for stone in stones:
                with ProgressBar("baking the haptic field for " + stone, unit="node") as bar:
                    baked_fields[stone] = default_field(scene, target=stone, progress=bar)
        session: contextlib.AbstractContextManager[SessionRecorder | None]
        if args.no_record:
            session = contextlib.nullcontext(None)
        else:
            try:
                session = SessionRecorder.open_session(
                    args.sessions_dir,
                    "rehearsal",
                    scene_path=scene.path,
                    urdf_path=world.urdf_path,
                    field_id=_field_id(baked_fields),
                    extra_metadata={
                        "stones": ",".join(stones),
                        "trials": args.mode,
                        "trainees": str(args.trainees),
                        "first_seed": str(args.seed),
                        "rate_hz": repr(float(args.rate_hz)),
                        "scale": repr(follow.scale),
                        "clutch_button": args.clutch_button,
                    },
                )
            except RecordingError as exc:
                print(f"pcnl-twin rehearse: cannot record the session: {exc}", file=sys.stderr)
                return 2
        with session as recorder:
            clock_s = 0.0  # the session's simulated clock: the trials run one after another on it
            for stone in stones:
                for seed, haptics in ((sd, h) for sd in range(args.seed, args.seed + args.trainees) for h in modes):
                    tag = trial_name(stone, haptics, seed if args.trainees > 1 else None)
                    if viewer is not None:
                        viewer.start_trial(tag, stone)
                    r = run_rehearsal(
                        scene,
                        gate,
                        world,
                        baked_fields.get(stone),
                        stone,
                        haptics=haptics,
                        rate_hz=args.rate_hz,
                        trainee_params=TraineeParams(seed=seed),
                        observers=observers,
                        recorder=recorder,
                        trial=tag,
                        clock_start_s=clock_s,
                        follow=follow,
                    )
                    clock_s = math.ceil(clock_s + float(r.t_s[-1])) + 1.0
                    results.append(r)
                    _print_trial(tag, r)
                    if viewer is not None:
                        viewer.end_trial(tag, r.score)
        stats = None if recorder is None else recorder.close()
    summary = [
        {
            "stone": r.stone,
            "haptics": r.haptics,
            **r.score.as_dict(),
            "approved": r.approved,
            "rejected": r.rejected,
            "reject_codes": r.reject_codes,
            "max_rcm_drift_m": r.max_rcm_drift_m,
            "min_surface_angle_deg": r.min_surface_angle_deg,
            "events": list(r.events),
        }
        for r in results
    ]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print_table3(results)
    _plot(out / "rehearsal.png", scene, results)
    print(f"\nwrote {out}/summary.json and {out}/rehearsal.png")
    hold_viewer(viewer, "the rehearsal")  # with --view: serve until Ctrl-C
    if stats is None:
        print("not recorded (--no-record): no session file, so no per-trial CSV logs to export")
        return 0
    recording = stats.path
    if stats.error is not None or stats.lost:
        problem = stats.error or f"{stats.lost} records were lost (the recorder's queue was full)"
        print(f"pcnl-twin rehearse: the recording {recording} is incomplete: {problem}", file=sys.stderr)
        return 1
    print(f"recorded the session to {recording}")
    print(f"  view it:              pcnl-twin replay {recording} --view  (or open it in Foxglove or Lichtblick)")
    print(f"  replay it:            pcnl-twin replay {recording}")
    print(f"  export its CSV logs:  pcnl-twin export {recording} --csv {out / 'csv'}")
    return 0
