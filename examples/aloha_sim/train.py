#!/usr/bin/env python3
"""Fits a completion detector for gym-aloha's transfer-cube or insertion task (`--task`) on its
MuJoCo ALOHA: records seeds with the oracle gate as LeRobot datasets (every executed step,
labelled from the stage's goal in the physics, scene.py `GOALS`; the oracle holds on for
`--hold` seconds after each goal stood, so that both phases are well represented), then
`seqrun head fit ... --detector --settle 1` on them, written where `demo.py --gate detector`
looks for it. The state the detector reads is what the driver measures (each gripper's pose
and opening, `agent_pos`), named in the file by the task file's `robot.state`.

The expert runs its plans with the timing variation of `--timing-seed N` (timing.py; default
1): recordings use timing streams of their own, and `demo.py` judges on another (its default
is 3), so that the detector is judged on a policy it was not fitted on.

`--settle`: a frame is fitted as done only once the goal has stood for that long, so the
detector says done about that much later and its errors near the boundary (a gripper closing
on the cube looks much like one that has lifted it) do not make it leave a stage early; repeat
it with `PROMPT=SECONDS` for a prompt of its own (`--settle 1 --settle "Insert the peg into the
socket=0.3"`). `--hold-arm ARM=SECONDS` holds on longer in one arm's stages. For the
insertion, without `--output` or options of the fit's inputs, two detectors are fitted on the
recording, one for its grasps and one for its insertion (`STAGE_FITS`), where `demo.py` looks
for them.

    cargo build --release
    MUJOCO_GL=osmesa python3 examples/aloha_sim/train.py --seeds 30
    MUJOCO_GL=osmesa python3 examples/aloha_sim/demo.py --gate detector --first-seed 120 --seeds 20

The fit holds out the last episodes (by seed) and prints the paper's Table I figures for the
training and the held-out ones; the demo then gates seeds the detector never saw.

Needs what demo.py needs.
"""

import argparse
import glob
import os
import shutil
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import demo  # noqa: E402
import expert  # noqa: E402


# The insertion's stages are gated by two detectors (`demo.stage_detectors`): the grasps'
# reads the three cameras and the two grippers' measured openings, not where the arms are (the
# opening tells a gripper still open around its part, which its camera can take for one that
# holds it, from a closed one; fitted on the wrist cameras alone, the socket's held-out KS was
# 0.77 and 0.68 for two fit seeds, 0.90 with the top camera); the insertion's reads the two
# wrist cameras at 48x64 and the grippers' measured poses and openings, fitted on the
# insertion's frames: how far the socket has come over the peg shows in the right wrist's view
# by a few pixels at 48x64, about one at 24x32 (fitted at 24x32 on the three cameras, on the
# same 80 episodes, its held-out KS was 0.909 against 0.933), and the top camera sees the
# assembly a few pixels wide. Its training images are moved by up to 5 pixels (`--shift`): fitted
# without, it learnt its training episodes frame for frame and missed insertions whose parts hung
# otherwise in the grippers (held-out KS 0.933 without, 0.958 with).
# (file's name, the prompts it is fitted on (None: all), the fit's options)
STAGE_FITS = {
    "insertion": [
        ("grasp", None, ["--state", "left_opening,right_opening"]),
        ("insert", ["Insert the peg into the socket"],
         ["--state-dims", "16", "--camera", "cam_left_wrist", "--camera", "cam_right_wrist", "--image", "48x64",
          "--shift", "5"]),
    ],
}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", choices=sorted(demo.TASKS), default="transfer")
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--hold", type=float, default=1.0, help="seconds the oracle holds on after each step succeeded")
    ap.add_argument("--miss", type=float, default=0.0, metavar="P",
                    help="the expert aims a grasp of the insertion beside its part with probability P, so that the "
                         "data holds failed grasps")
    ap.add_argument("--miss-by", default=None, metavar="M[,M2]",
                    help="how far beside its part --miss aims a grasp: M metres (default 0.04), or drawn between M "
                         "and M2 for each missed grasp, so that some touch their part without holding it "
                         "(expert.py --miss-by)")
    ap.add_argument("--drop", type=float, default=0.0, metavar="P",
                    help="the expert's right gripper lets go of the cube early in a handover with probability P "
                         "(expert.py --drop)")
    ap.add_argument("--miss-insert", type=float, default=0.0, metavar="P",
                    help="the expert aims an insertion attempt at the socket's rim with probability P, so that the "
                         "data holds failed insertions")
    ap.add_argument("--timing-seed", type=int, default=1, metavar="N",
                    help="the expert's timing variation stream (expert.py --timing-seed; -1: the plans as written) "
                         "[default: 1; demo.py judges on 3]")
    ap.add_argument("--image", default="96x128", help="camera image size HxW the driver renders")
    ap.add_argument("--input", default="24x32",
                    help="the detector's input size HxW (where a fit of STAGE_FITS sets none of its own)")
    ap.add_argument("--record-every", type=int, default=5, help="record every Nth executed step")
    ap.add_argument("--epochs", type=int, default=15)
    ap.add_argument("--settle", action="append", metavar="[PROMPT=]SECONDS",
                    help="a frame counts as done once the reward has held the stage's level this many seconds; "
                         "repeatable, with PROMPT= for one prompt's (default 1)")
    ap.add_argument("--state-dims", type=int, metavar="N",
                    help="fit on the first N state values only (seqrun head fit --state-dims): 16 reads the grippers' "
                         "measured poses and openings, not the joint angles")
    ap.add_argument("--state", metavar="NAME,...",
                    help="fit on these state values only, by name (seqrun head fit --state; the task file's "
                         "robot.state names them)")
    ap.add_argument("--camera", action="append", default=[], metavar="NAME",
                    help="fit on this camera only (repeatable; seqrun head fit --camera): the wrist cameras see a "
                         "held part in the same place in their view wherever it was picked up")
    ap.add_argument("--no-state", action="store_true",
                    help="fit on the cameras alone (seqrun head fit --no-state)")
    ap.add_argument("--stagger", type=float, default=0.0, metavar="S",
                    help="one arm's stages (the left on even seeds, the right on odd) hold on S seconds more than "
                         "--hold, so the data shows one arm at home while the other still holds its part")
    ap.add_argument("--hold-arm", action="append", default=[], metavar="ARM=SECONDS",
                    help="--hold for the stages of one arm (left, right, or both: the insertion), so that a stage "
                         "whose done phase is short has more done frames; repeatable (expert.py --hold-arm)")
    ap.add_argument("--gate", choices=["oracle", "detector"], default="oracle",
                    help="what gates the recorded runs: the oracle, or a detector fitted before (--detector; the "
                         "expert then sends no p), so that the data shows the scenes that detector leads to; the "
                         "labels come from the env's reward either way")
    ap.add_argument("--detector", help="the detector of --gate detector")
    ap.add_argument("--pool", action="append", default=[], metavar="DIR",
                    help="fit the datasets recorded before in DIR (DIR/seed-N) with these; repeatable (this run's "
                         "episodes come last, so its last seeds are the held-out ones)")
    ap.add_argument("--fit-seed", type=int, default=0)
    ap.add_argument("--clock", choices=["steps", "wall"], default="steps",
                    help="the recorded runs' time (seqrun run --clock, as demo.py): `steps`, so that the same seeds "
                         "record the same episodes every time")
    ap.add_argument("--no-fit", action="store_true", help="record only (keep the datasets with --data)")
    ap.add_argument("--data", help="keep the recorded datasets here (default: a temporary directory)")
    ap.add_argument("-o", "--output", default=None,
                    help="one detector for every stage, here [default: examples/aloha_sim/detectors/TASK.safetensors; "
                         "for the insertion, without --output, --camera, --no-state or --state-dims, two: "
                         "detectors/insertion-grasp.safetensors and detectors/insertion-insert.safetensors]")
    ap.add_argument("--stage", action="append", default=[], metavar="NAME",
                    help="of a task fitted as several detectors (the insertion: grasp, insert), fit this one only "
                         "(repeatable), so that one detector is refitted without the others changing")
    ap.add_argument("--seqrun", default=os.path.join(demo.ROOT, "target", "release", "seqrun"))
    args = ap.parse_args()
    if not os.path.exists(args.seqrun):
        sys.exit(f"{args.seqrun} not found: build it with `cargo build --release`")
    if args.no_fit and not args.data:
        ap.error("--no-fit records for a later fit: name where with --data DIR")
    if (args.gate == "detector") != bool(args.detector):
        ap.error("--gate detector needs --detector FILE, and --detector needs --gate detector")
    stages = [name for name, _, _ in STAGE_FITS.get(args.task, [])]
    for name in args.stage:
        if name not in stages:
            ap.error(f"--stage {name}: the {args.task} task's detectors are {', '.join(stages) or 'one, not by stage'}")
    if args.stage and (args.output or args.state_dims is not None or args.state or args.camera or args.no_state):
        ap.error("--stage fits a stage's detector with its own options: not with --output, --state-dims, --state, "
                 "--camera or --no-state")
    for pool in args.pool:
        # A mistyped pool would otherwise fit without it, silently.
        if not glob.glob(os.path.join(pool, "seed-*")):
            ap.error(f"--pool {pool}: no recorded datasets (seed-N) there")
    for spec in args.hold_arm:
        # Checked here: the expert would refuse it in every episode, each a failed recording.
        try:
            expert.parse_hold_arm(spec)
        except ValueError as e:
            ap.error(str(e))
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    output = args.output or os.path.join(HERE, "detectors", f"{args.task}.safetensors")
    os.makedirs(os.path.dirname(os.path.abspath(output)), exist_ok=True)
    os.makedirs(os.path.join(HERE, "detectors"), exist_ok=True)
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    data = args.data or tempfile.mkdtemp(prefix="aloha-data-")
    try:
        rec = argparse.Namespace(gate=args.gate, hold=args.hold, record=data, record_every=args.record_every,
                                 image=args.image, vla="zenoh", seqrun=args.seqrun, budget=None, task=args.task,
                                 miss=args.miss, miss_by=args.miss_by, miss_insert=args.miss_insert, drop=args.drop,
                                 timing_seed=None if args.timing_seed < 0 else args.timing_seed, clock=args.clock)
        with tempfile.TemporaryDirectory() as tmp:
            task = demo.task_file(args.task, args.detector, tmp)
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                rec.hold_arm = list(args.hold_arm)
                if args.stagger:
                    rec.hold_arm.append(f"{'left' if seed % 2 == 0 else 'right'}={args.hold + args.stagger}")
                done, events, state, took = demo.episode(rec, seed, task, tmp)
                run = demo.judge_run(args.task, events, state)
                print(f"recorded seed {seed}: seqrun {run['outcome']} in {took:.1f} s, "
                      f"{'success' if run['success'] else 'failure'}", flush=True)
        if args.no_fit:
            return 0
        by_seed = lambda d: int(d.rsplit("-", 1)[1])  # noqa: E731
        datasets = [d for pool in [*args.pool, data]
                    for d in sorted(glob.glob(os.path.join(pool, "seed-*")), key=by_seed)]
        common = [args.seqrun, "head", "fit", *datasets, "--detector",
                  "--epochs", str(args.epochs), "--seed", str(args.fit_seed),
                  *[a for s in (args.settle or ["1"]) for a in ("--settle", s)]]
        # The input size: --input, where a stage's fit does not set its own.
        size = lambda options: [] if "--image" in options else ["--image", args.input]  # noqa: E731
        own = (["--state-dims", str(args.state_dims)] if args.state_dims is not None else []) + \
            (["--state", args.state] if args.state else []) + \
            [a for c in args.camera for a in ("--camera", c)] + (["--no-state"] if args.no_state else [])
        # The fit's figures, as JSON, beside the demo's results (the README's come from them).
        report = lambda path: ["--report", os.path.join(  # noqa: E731
            HERE, "results", "fit-" + os.path.basename(path).replace(".safetensors", ".json"))]
        if args.output or own or args.task not in STAGE_FITS:
            fits = [[*common, *size(own), *own, "-o", output, *report(output)]]
        else:
            fits = []
            for name, prompts, options in STAGE_FITS[args.task]:
                if args.stage and name not in args.stage:
                    continue
                out = os.path.join(HERE, "detectors", f"{args.task}-{name}.safetensors")
                fits.append([*common, *[a for p in prompts or [] for a in ("--prompt", p)], *size(options), *options,
                             "-o", out, *report(out)])
        for fit in fits:
            print(" ".join(fit[:3]) + f" <{len(datasets)} datasets> " + " ".join(fit[3 + len(datasets):]),
                  flush=True)
            rc = subprocess.run(fit).returncode
            if rc:
                return rc
        return 0
    finally:
        if not args.data:
            shutil.rmtree(data, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
