"""How much of the future lateral course a trained maxv1 checkpoint's image features hold, and the
held-out predictions a planner would make if it read that course out as well as a linear probe.

The probe is a ridge regression, one per waypoint step and axis, fitted on a training index
from the vision tower's output for the sample's frame (the merged image tokens, flattened in
order, so the probe knows where each token lies in the image) to the ground-truth waypoint,
and applied to the held-out index. Its ridge strength is chosen by 5-fold cross-validation on
the training samples (y at 3 s). Two weaker readouts are scored beside it: the mean of the
image tokens (a bag of tokens, no position: what attention with position-blind scores can
form) and the frame itself at 32x18 grey levels (what is there to read before any learning).

Written to --out:
  probe.json           correlation and R^2 of y and x at 3 s on the held-out samples, per readout
  pred_probe_y.jsonl   the model's own predictions (--pred) with y of every step from the probe
  pred_probe_xy.jsonl  both coordinates from the probe
Samples without a valid step keep the model's prediction, so both files score with
`maxv1 metrics --pred FILE --gt VAL --dataroot WORLD` (L2, collision rate and its attribution).

Usage: pip install torch "transformers>=5" safetensors pillow numpy
       python tools/lateral_probe.py CKPT --train TRAIN.jsonl --val VAL.jsonl --dataroot WORLD \
           --pred PRED.jsonl --out DIR [--stride 4]
CKPT is a checkpoint folder as `maxv1 train` writes it (e.g. maxv1-demo/model/best); --stride
takes every n-th training sample (the demo's 12,800 at 4: 3,200, a minute on 2 cores).
"""
import argparse
import json
import pathlib
import sys

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from maxv1_torch import MaxV1  # noqa: E402

STEP_3S = 5
ALPHAS = [1e1, 1e2, 1e3, 1e4]


def read_index(path, stride):
    rows = [json.loads(line) for line in open(path)][::stride]
    return [r for r in rows if any(r["valid"])]


@torch.no_grad()
def features(model, rows, dataroot, batch=16):
    """Per sample: the flattened image tokens, their mean, and the 32x18 grey frame."""
    tokens, pooled, pixels = [], [], []
    for i in range(0, len(rows), batch):
        images = [Image.open(dataroot / r["image"]).convert("RGB") for r in rows[i:i + batch]]
        vis = model.images(images=images, return_tensors="pt")
        out = model.vlm.model.visual(vis["pixel_values"], grid_thw=vis["image_grid_thw"])
        out = getattr(out, "pooler_output", out).reshape(len(images), -1, model.vlm.config.text_config.hidden_size)
        tokens.append(out.flatten(1).numpy())
        pooled.append(out.mean(1).numpy())
        pixels.append(np.stack([np.asarray(im.resize((32, 18), Image.BILINEAR).convert("L"), np.float64).ravel() / 255
                                for im in images]))
    return {"tokens": np.concatenate(tokens), "pooled": np.concatenate(pooled), "pixels": np.concatenate(pixels)}


class Ridge:
    """Ridge regression in its dual form (fewer samples than features), features standardised."""

    def __init__(self, x):
        self.mu, self.sd = x.mean(0), x.std(0) + 1e-6
        self.x = (x - self.mu) / self.sd
        self.gram = self.x @ self.x.T

    def dual(self, rows, y, alpha):
        g = self.gram[np.ix_(rows, rows)]
        return np.linalg.solve(g + alpha * np.eye(len(g)), y - y.mean())

    def standardised(self, x):
        """New samples' features scaled as the training samples' were."""
        return (x - self.mu) / self.sd

    def fit_predict(self, rows, y, alpha, z_new):
        """Fitted on the training samples `rows` (indices or a boolean mask) to `y`, applied to
        the standardised features `z_new`."""
        return z_new @ (self.x[rows].T @ self.dual(rows, y, alpha)) + y.mean()

    def fit_predict_train(self, rows, y, alpha, new):
        """As `fit_predict`, applied to the training samples `new` (cross-validation)."""
        return self.gram[np.ix_(new, rows)] @ self.dual(rows, y, alpha) + y.mean()


def choose_alpha(ridge, valid, y, scene, folds=5):
    """The ridge strength of least cross-validated squared error on the training samples, the
    folds whole scenes (a scene's keyframes, 0.5 s apart, nearly repeat each other)."""
    idx = np.flatnonzero(valid)
    number = {name: i for i, name in enumerate(sorted(set(scene)))}
    fold = np.array([number[scene[i]] % folds for i in idx])

    def cv_error(alpha):
        err = 0.0
        for f in range(folds):
            fit, held = idx[fold != f], idx[fold == f]
            err += ((ridge.fit_predict_train(fit, y[fit], alpha, held) - y[held]) ** 2).sum()
        return err
    return min(ALPHAS, key=cv_error)


def scores(pred, truth):
    return {"corr": float(np.corrcoef(pred, truth)[0, 1]), "r2": float(1 - ((pred - truth) ** 2).mean() / truth.var())}


def readouts(ftr, fva, train, val):
    """The probes' scores at 3 s per readout, and the token probe's waypoints of `val` [n, 10, 2]."""
    wp = lambda rows: np.array([r["waypoints"] for r in rows], np.float64)
    ok = lambda rows: np.array([r["valid"] for r in rows], bool)
    ytr, mtr, yva, mva = wp(train), ok(train), wp(val), ok(val)
    scenes = [r["scene"] for r in train]
    out, probe = {}, np.zeros_like(yva)
    for name in ["tokens", "pooled", "pixels"]:
        ridge = Ridge(ftr[name])
        alpha = choose_alpha(ridge, mtr[:, STEP_3S], ytr[:, STEP_3S, 1], scenes)
        z_val = ridge.standardised(fva[name])
        out[name] = {"alpha": alpha, "features": int(ftr[name].shape[1])}
        for axis, key in [(1, "y_3s"), (0, "x_3s")]:
            # The token probe predicts every step (the prediction files); the others 3 s only.
            for k in range(10) if name == "tokens" else [STEP_3S]:
                p = ridge.fit_predict(mtr[:, k], ytr[mtr[:, k], k, axis], alpha, z_val)
                if name == "tokens":
                    probe[:, k, axis] = p
                if k == STEP_3S:
                    out[name][key] = scores(p[mva[:, k]], yva[mva[:, k], k, axis])
    return out, probe, (yva, mva)


def write_mixed(own, val, probe, path, axes):
    """The model's predictions `own` with the probe's coordinates `axes` at every step of `val`."""
    mixed = {t: [list(map(float, w)) for w in ws] for t, ws in own.items()}
    for i, r in enumerate(val):
        for k in range(10):
            for axis in axes:
                mixed[r["sample_token"]][k][axis] = float(probe[i, k, axis])
    with open(path, "w") as f:
        f.writelines(json.dumps({"sample_token": t, "waypoints": w}) + "\n" for t, w in mixed.items())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint", type=pathlib.Path)
    ap.add_argument("--train", type=pathlib.Path, required=True)
    ap.add_argument("--val", type=pathlib.Path, required=True)
    ap.add_argument("--dataroot", type=pathlib.Path, required=True)
    ap.add_argument("--pred", type=pathlib.Path, required=True, help="the model's predictions of --val")
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--stride", type=int, default=4)
    a = ap.parse_args()
    own = {r["sample_token"]: r["waypoints"] for r in map(json.loads, open(a.pred))}
    train, val = read_index(a.train, a.stride), read_index(a.val, 1)
    missing = [r["sample_token"] for r in val if r["sample_token"] not in own]
    if missing:
        sys.exit(f"{a.pred}: no prediction for {len(missing)} samples of {a.val} (first: {missing[0]})")
    model = MaxV1(a.checkpoint)
    ftr, fva = features(model, train, a.dataroot), features(model, val, a.dataroot)
    report = {"checkpoint": str(a.checkpoint), "train_samples": len(train), "val_samples": len(val)}
    report["readouts"], probe, (yva, mva) = readouts(ftr, fva, train, val)
    mine = np.array([own[r["sample_token"]] for r in val])
    at = mva[:, STEP_3S]
    report["readouts"]["model"] = {key: scores(mine[at, STEP_3S, axis], yva[at, STEP_3S, axis])
                                   for axis, key in [(1, "y_3s"), (0, "x_3s")]}
    a.out.mkdir(parents=True, exist_ok=True)
    write_mixed(own, val, probe, a.out / "pred_probe_y.jsonl", [1])
    write_mixed(own, val, probe, a.out / "pred_probe_xy.jsonl", [0, 1])
    (a.out / "probe.json").write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
