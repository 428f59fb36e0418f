"""Reads a maxv1 run's TensorBoard event files with TensorBoard's own reader and checks them
against the run's metrics.jsonl: every logged step's train/loss, train/lr and train/p_ss, and
every validation's val/l2_avg_3s and val/l2_max_3s, to f32 precision. After a resume, the
reader's purge of orphaned steps (the SessionLog START that maxv1 writes) must leave exactly one
value per step.

Usage: pip install tensorboard && python tools/tensorboard_check.py RUN_FOLDER

Run by hand with tensorboard 2.22.0 on a tiny-model run killed with `kill -9` after logging
step 5 past its step-4 checkpoint, then resumed to step 8: the reader purged the orphaned
step 5 of the first file ("Removing 5 scalars") and the 24 values checked equal metrics.jsonl.
"""
import json
import pathlib
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def main(run: pathlib.Path) -> None:
    acc = EventAccumulator(str(run / "tensorboard"), purge_orphaned_data=True)
    acc.Reload()
    tags = sorted(acc.Tags()["scalars"])
    print(f"{run / 'tensorboard'}: {len(tags)} scalar tags: {', '.join(tags)}")
    series = {t: {e.step: e.value for e in acc.Scalars(t)} for t in tags}
    counts = {t: len(acc.Scalars(t)) for t in tags}
    steps, vals = [], []
    for line in (run / "metrics.jsonl").read_text().splitlines():
        rec = json.loads(line)
        (vals if "val" in rec else steps).append(rec)
    checked = 0
    for rec in steps:
        for tag, key in [("train/loss", "loss"), ("train/lr", "lr"), ("train/p_ss", "p_ss")]:
            got, want = series[tag][rec["step"]], rec[key]
            assert abs(got - want) <= 1e-6 * max(1.0, abs(want)), (tag, rec["step"], got, want)
            checked += 1
    for rec in vals:
        for tag, key in [("val/l2_avg_3s", "l2_avg"), ("val/l2_max_3s", "l2_max")]:
            got, want = series[tag][rec["step"]], rec["val"][key]["3s"]
            assert abs(got - want) <= 1e-6 * max(1.0, abs(want)), (tag, rec["step"], got, want)
            checked += 1
    assert counts["train/loss"] == len(steps), (counts["train/loss"], len(steps))
    print(f"{checked} values equal metrics.jsonl ({len(steps)} steps, {len(vals)} validations); "
          f"one value per step after {len(list((run / 'tensorboard').iterdir()))} event file(s)")


if __name__ == "__main__":
    main(pathlib.Path(sys.argv[1]))
