"""The judge of a run on gym-aloha's MuJoCo ALOHA: what each stage transition was worth, read
from the physics after the robot went home, and whether the run succeeded, read at its end.
One function for `demo.py`, the ROS 2 demo and the tests; its output is the results file's.

For each stage attempt that ended (a `transition` out of a stage), from the driver's summary of
it (driver.py: the `truth` event with `detail` at the homing that ended it):

- `early`: the gate said done (reason `completion`, a budget's too, or `operator`) and the
  stage's goal (scene.py, `GOALS`) does not stand once the robot is home again (for the last
  stage of a task that ends with `end: stay`, once it has stood still as long as a homing
  takes, read at the run's end);
- `on_time` or `late`: said done and the goal stands after the home; `late_ms` is the time from
  the goal first standing in the attempt to the robot's stop, and the verdict is `late` when
  that exceeds `late_after_ms` (default 3 s);
- `missed`: the attempt timed out (or failed) with its goal standing when the robot stopped:
  the gate never said so;
- an attempt that timed out with its goal not standing is not a verdict (the gate was right not
  to end it, whether the goal never stood or stood and fell again, a part slipping): it is
  counted as `failed_attempts`.

An attempt whose timeout ended the run (no retry left) has no transition after its stop; it is
judged as a timeout all the same.

A run succeeds when seqrun's outcome is `success` and the task's goal (`TASK_GOAL`) stands at
its end, after the last motion and the hold (`demo.py` asks the driver with `settle`); the
env's final and highest staged reward are reported beside it, never as success.
"""

import statistics

from scene import GOALS, TASK_GOAL, goal_of

STEP_MS = 20.0
LATE_AFTER_MS = 3000.0
# How long the end of a run is held before it is read, in steps: as long as the insertion's
# test of a stop (scene.STOP_STEPS).
END_HOLD = 100
# Reasons of a transition in which the gate, a budget or the operator said the stage done.
SAID_DONE = ("completion", "operator")


def stage_goal(task, prompt):
    """The goal of the stage with this prompt (scene.goal_of; a recovery's re-pick has the
    pick's), or None for what is not a stage of the task (a region's join)."""
    if prompt is None:
        return None
    goal = goal_of(prompt)
    return goal if goal in GOALS[task] else None


def judge_run(task, events, final, late_after_ms=LATE_AFTER_MS):
    """The run's results: `outcome`, `success`, `final_reward`, `max_reward`, `goal_at_end`,
    `stages` ([{stage, attempt, verdict, late_ms}]) and `failed_attempts`. `events` is the
    trace, `final` the driver's state at the run's end (`aloha/state` with `settle`), or None
    when the driver could not be asked (the run then fails)."""
    summaries = {}
    arm_of = {}
    attempt = {}
    prompt = {}
    # The stage attempts that timed out and were not yet closed by a transition: one whose
    # timeout ended the run (no retry left, `abort`) has no transition after it.
    timed_out = set()
    stages, failed = [], 0

    def close(stage, reason):
        nonlocal failed
        goal = stage_goal(task, prompt.get(stage))
        if goal is None:
            return
        arm = arm_of.get(stage, "all")
        summary = summaries.pop(arm, None)
        if summary is None:
            # No home after it (the task's `end: stay`, or a run cut short): the attempt
            # still open at the end, with what stands then.
            summary = dict((final or {}).get("open", {}).get(arm, {}))
            summary["after"] = (final or {}).get("goals", {})
        stood = summary.get("stood", {}).get(goal)
        stopped = summary.get("stopped")
        after = bool(summary.get("after", {}).get(goal))
        late = (stopped - stood) * STEP_MS if stood is not None and stopped is not None else None
        if reason in SAID_DONE:
            if not after:
                verdict = "early"
            elif late is not None and late > late_after_ms:
                verdict = "late"
            else:
                verdict = "on_time"
            late = max(late or 0.0, 0.0) if verdict != "early" else None
        elif summary.get("at_stop", {}).get(goal):
            verdict = "missed"
        else:
            failed += 1
            return
        stages.append({"stage": stage, "attempt": attempt.get(stage, 1), "verdict": verdict, "late_ms": late})

    for e in events:
        kind = e.get("event")
        if kind == "stage_started":
            # A stage of a parallel region goes home with its arm alone; the others as a whole.
            arm_of[e["stage"]] = e["arm"] if e.get("branch") else "all"
            attempt[e["stage"]] = e.get("attempt", 1)
            prompt[e["stage"]] = e.get("prompt")
            timed_out.discard(e["stage"])
        elif kind == "truth" and isinstance(e.get("detail"), dict):
            summaries[e["detail"].get("arm", "all")] = e["detail"]
        elif kind == "stop" and e.get("reason") == "timeout" and e.get("stage") in prompt:
            timed_out.add(e["stage"])
        elif kind == "transition":
            timed_out.discard(e["from"])
            close(e["from"], e["reason"])
        elif kind == "run_finished":
            # The attempts whose timeout ended the run: judged as a timeout's transition.
            for stage in sorted(timed_out):
                close(stage, "timeout")
            timed_out.clear()
    outcome = next((e.get("outcome") for e in reversed(events) if e.get("event") == "run_finished"), "no trace")
    goal = TASK_GOAL[task]
    at_end = bool(final and final.get("goals", {}).get(goal))
    return {
        "outcome": outcome,
        "success": outcome == "success" and at_end,
        "goal_at_end": at_end,
        "final_reward": final.get("reward") if final else None,
        "max_reward": final.get("max_reward") if final else None,
        "stages": stages,
        "failed_attempts": failed,
    }


def summarize(runs):
    """The figures of a set of judged runs: successes, verdict counts, lateness of the stages
    said done on time or late (mean, p95), in ms."""
    verdicts = [s for r in runs for s in r["stages"]]
    count = {v: sum(1 for s in verdicts if s["verdict"] == v) for v in ("on_time", "late", "early", "missed")}
    late = sorted(s["late_ms"] for s in verdicts if s["verdict"] in ("on_time", "late"))
    return {
        "runs": len(runs),
        "success": sum(1 for r in runs if r["success"]),
        "outcome_success": sum(1 for r in runs if r["outcome"] == "success"),
        "max_reward_4": sum(1 for r in runs if r["max_reward"] == 4),
        **count,
        "failed_attempts": sum(r["failed_attempts"] for r in runs),
        "lateness_mean_ms": round(statistics.mean(late), 1) if late else None,
        "lateness_p95_ms": late[int(0.95 * (len(late) - 1))] if late else None,
    }
