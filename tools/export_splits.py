"""Writes the official nuScenes scene-name lists (nuscenes-devkit `nuscenes/utils/splits.py`)
as one text file per split into maxv1-data/data/splits/.

Usage: pip install nuscenes-devkit && python tools/export_splits.py
The lists are read with `ast` from the installed module's source, so nothing of the devkit runs.
"""
import ast
import inspect
import pathlib

import nuscenes.utils.splits as splits

tree = ast.parse(inspect.getsource(splits))
lists = {}
for node in tree.body:
    if isinstance(node, ast.Assign) and isinstance(node.value, ast.List):
        lists[node.targets[0].id] = [e.value for e in node.value.elts]

out = pathlib.Path(__file__).resolve().parent.parent / "maxv1-data" / "data" / "splits"
out.mkdir(parents=True, exist_ok=True)
lists["train"] = sorted(set(lists["train_detect"] + lists["train_track"]))  # as splits.py does
for name in ["train", "val", "test", "mini_train", "mini_val", "train_detect", "train_track"]:
    (out / f"{name}.txt").write_text("\n".join(lists[name]) + "\n")
    print(name, len(lists[name]))
