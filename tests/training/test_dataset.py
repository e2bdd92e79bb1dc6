"""Dataset files: the documented arrays, byte-identical across runs, and a killed run resumes to the same files."""
from __future__ import annotations

import json

import numpy as np
import pytest

from usdfrac_training import dataset as D


def _tree(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_examples_hold_the_documented_arrays(tiny_dataset, tiny_config):
    examples = list(D.iter_dataset(tiny_dataset, min_labellings=0))
    assert len(examples) == 4
    ex = examples[0]
    n = len(ex.cloud.volume)
    assert ex.cloud.centroid.shape == (n, 3) and np.abs(ex.cloud.centroid).max() <= 0.5 + 1e-9
    assert ex.cloud.pairs.shape[1] == 2 and len(ex.cloud.contact_area) == len(ex.cloud.pairs)
    assert ex.labels.labels.shape[1] == n and ex.labels.labels.dtype == np.int16
    for key in ("shape_id", "family", "split", "shape_seed", "shape_params", "cells", "site_seed",
                "generator_version", "tessellation"):
        assert key in ex.meta
    physics = D.load_physics(tiny_dataset / "shapes" / f"{ex.shape_id}.npz")
    assert physics.fractures.labels.shape[1] == len(physics.mesh.tets)
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    assert D.GeneratorConfig.from_json(manifest["config"]) == tiny_config


def test_resumed_generation_equals_an_uninterrupted_one(tmp_path, tiny_config, tiny_dataset, monkeypatch):
    out = tmp_path / "resumed"
    save = D.save_example
    calls = []

    def save_then_die(path, *args):
        if len(calls) == 3:  # killed in the middle of the second shape, with a half-written file left behind
            (path.parent / f".{path.name}.tmp-999").write_bytes(b"partial")
            raise KeyboardInterrupt
        calls.append(path)
        save(path, *args)

    monkeypatch.setattr(D, "save_example", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        D.generate(out, 2, config=tiny_config)
    monkeypatch.setattr(D, "save_example", save)
    assert D.generate(out, 2, config=tiny_config) == 1  # only the unfinished shape is made again
    assert _tree(out) == _tree(tiny_dataset)
    assert D.generate(out, 2, config=tiny_config) == 0


def test_a_folder_made_with_another_configuration_is_refused(tmp_path, tiny_config, tiny_dataset):
    import dataclasses
    import shutil

    shutil.copytree(tiny_dataset, tmp_path / "copy")
    with pytest.raises(D.DatasetError, match="another configuration"):
        D.generate(tmp_path / "copy", 2, config=dataclasses.replace(tiny_config, seed=1))


def test_splits_are_by_shape():
    splits = [D.split_of(j) for j in range(16)]
    assert splits.count("test") == 4 and splits.count("val") == 2
    config = D.GeneratorConfig()
    plans = [D.plan(i, config) for i in range(40)]
    assert len({p.shape_id for p in plans}) == 40
    assert {p.family for p in plans if p.split == "test"} == set(config.families)
    meshes = ("/data/cow.obj", "/data/spot.obj")  # mesh files are held out unless the folder is made to train on
    assert [D.plan(i, D.GeneratorConfig(meshes=meshes)).split for i in range(2)] == ["test", "test"]
    trained = [D.plan(i, D.GeneratorConfig(meshes=meshes, mesh_split="train")) for i in range(2)]
    assert [p.split for p in trained] == ["train", "train"] and trained[1].shape_id == "mesh_spot"
    # a folder made before the option resumes as held out
    old = D.GeneratorConfig(meshes=meshes).to_json()
    del old["mesh_split"]
    assert D.GeneratorConfig.from_json(old) == D.GeneratorConfig(meshes=meshes)


def test_two_jobs_give_the_same_files_as_one(tmp_path, tiny_config, tiny_dataset):
    D.generate(tmp_path / "two", 2, config=tiny_config, jobs=2)
    assert _tree(tmp_path / "two") == _tree(tiny_dataset)


def test_a_split_alone_gives_the_same_files_as_a_full_run(tmp_path, tiny_config, tiny_dataset):
    out = tmp_path / "held-out"
    assert D.generate(out, 2, config=tiny_config, split="test") == 0  # the two tiny shapes are members 0: train
    assert not list((out / "examples").iterdir())
    assert D.generate(out, 2, config=tiny_config, split="train") == 2
    assert _tree(out) == _tree(tiny_dataset)


def test_every_drawn_impact_is_kept_with_its_fracture_and_old_data_replays_them(tiny_dataset, tiny_config):
    import dataclasses

    path = sorted((tiny_dataset / "shapes").glob("*.npz"))[0]
    physics = D.load_physics(path)
    fr = physics.fractures
    assert fr.drawn.shape == (tiny_config.impacts.impacts, 6)
    kept = fr.drawn_fracture[fr.drawn_fracture >= 0]
    # a fracture's multiplicity counts its impacts, and one from a mode its mode too
    np.testing.assert_array_equal(np.bincount(kept, minlength=len(fr.labels)) + (fr.source >= 0), fr.multiplicity)
    fractures, first = np.unique(kept, return_index=True)
    from_impacts = fr.source[fractures] < 0  # the first impact giving each fracture that no mode gave
    np.testing.assert_array_equal(fr.drawn[np.flatnonzero(fr.drawn_fracture >= 0)[first]][from_impacts],
                                  fr.impact[fractures][from_impacts])
    old = dataclasses.replace(physics, fractures=dataclasses.replace(fr, drawn=None, drawn_fracture=None))
    replayed = D.with_drawn_impacts(old, tiny_config).fractures
    np.testing.assert_array_equal(replayed.drawn, fr.drawn)
    np.testing.assert_array_equal(replayed.drawn_fracture, fr.drawn_fracture)
    wrong = dataclasses.replace(old, meta=dict(old.meta, shape_seed=old.meta["shape_seed"] + 1))
    with pytest.raises(D.DatasetError, match="does not give the stored fractures"):
        D.with_drawn_impacts(wrong, tiny_config)
