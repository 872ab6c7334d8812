"""The validation split holds out whole source files, their mirrored copies with them."""
from __future__ import annotations

import numpy as np

from touchwalker_train import data


def manifest_with(files_per_content: dict[str, int], mirror: bool = True) -> dict:
    clips = []
    for content, n in files_per_content.items():
        for i in range(n):
            file = f"dataset-2_{content}_style_{i:03d}.bvh.gz"
            for mirrored in [False, True] if mirror else [False]:
                swapped = content.replace("left", "right") if mirrored else content
                clips.append({"file": file, "content": swapped, "mirrored": mirrored})
    return {"clips": clips}


def fake_dataset(manifest: dict, samples_per_clip: int = 3) -> data.Dataset:
    n = len(manifest["clips"]) * samples_per_clip
    clip = np.repeat(np.arange(len(manifest["clips"]), dtype=np.int32), samples_per_clip)
    return data.Dataset(manifest, "0" * 64, np.zeros((n, 1), np.float32), np.zeros((n, 1), np.float32), clip)


def check_split(ds: data.Dataset):
    train, val, held = data.split(ds)
    assert len(train) + len(val) == len(ds.clip)
    assert len(np.intersect1d(train, val)) == 0
    train_clips, val_clips = set(ds.clip[train].tolist()), set(ds.clip[val].tolist())
    assert not train_clips & val_clips, "a clip is in both splits"
    clips = ds.manifest["clips"]
    assert {clips[i]["file"] for i in val_clips} == set(held)
    assert not {clips[i]["file"] for i in train_clips} & set(held), "a held-out file's clip (or mirror) is trained on"
    for i, c in enumerate(clips):
        assert (i in val_clips) == (c["file"] in held)
    return train, val, held


def test_every_tenth_file_per_content_is_held_out():
    manifest = manifest_with({"walk": 25, "run": 10, "walk-turn-left": 4, "dash": 1})
    held = data.validation_files(manifest)
    walk = sorted(f for f in held if "_walk_" in f)
    assert walk == ["dataset-2_walk_style_005.bvh.gz", "dataset-2_walk_style_015.bvh.gz"]
    assert [f for f in held if "_run_" in f] == ["dataset-2_run_style_005.bvh.gz"]
    assert [f for f in held if "turn-left" in f] == ["dataset-2_walk-turn-left_style_000.bvh.gz"]
    # A content's only file stays in training.
    assert not [f for f in held if "_dash_" in f]
    train, _, _ = check_split(fake_dataset(manifest))
    trained_contents = {manifest["clips"][i]["content"] for i in fake_dataset(manifest).clip[train]}
    assert {"walk", "run", "walk-turn-left", "walk-turn-right", "dash"} <= trained_contents


def test_mirrored_copies_follow_their_source_even_under_another_content():
    # The mirror of a left turn is labelled a right turn; it must still follow its file.
    manifest = manifest_with({"walk-turn-left": 3, "walk-turn-right": 3})
    _, val, held = check_split(fake_dataset(manifest))
    assert len(held) == 2 and len(val) == 4 * 3


def test_single_file_contents_keep_training_data():
    ds = fake_dataset(manifest_with({"walk": 1, "run": 1}))
    train, val, held = data.split(ds)
    assert len(train) == len(ds.clip) and len(val) == 0 and held == []


def test_the_tiny_dataset_split(dataset):
    train, val, held = check_split(dataset)
    # Of the two walk files the first is held out; run and the turn have one file each.
    assert held == ["dataset-1_walk_normal_001.bvh.gz"]
    assert len(train) > 0 and len(val) > 0
    clips = dataset.manifest["clips"]
    val_clips = sorted(set(dataset.clip[val].tolist()))
    assert [clips[i]["mirrored"] for i in val_clips] == [False, True]
    # The tensors agree with the manifest's clip boundaries.
    for i, c in enumerate(clips):
        rows = np.flatnonzero(dataset.clip == i)
        assert rows[0] == c["first_sample"] and len(rows) == c["samples"] == rows[-1] - rows[0] + 1
