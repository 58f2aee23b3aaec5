"""Datasets: collection, atomic and resumable writes, loading errors, training runs, recordings."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

import softfinger_env.datagen.collect as collect_mod
from perception.dataset import DatasetError, concat_datasets, load_dataset
from perception.recordings import import_recording, load_calibration
from perception.train import TrainConfig, train
from softfinger_env.datagen.collect import CollectConfig, collect, frames_per_sequence
from softfinger_env.datagen.recording import write_recording

SMALL = CollectConfig(n_samples=40, frame_stride=4, test_fraction=0.25, seed=3)


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    return collect(tmp_path_factory.mktemp("ds") / "small", SMALL, progress=False)


def test_collected_dataset_has_labels_images_and_config(small_dataset):
    ds = load_dataset(small_dataset)
    assert len(ds) == 40 and ds.info["collect_config"]["n_samples"] == 40
    assert ds.info["finger_config"]["chambers"]["max_pressure_kpa"] == 100.0
    assert ds.load_image(0).shape == (480, 640, 3)
    assert set(ds.split) == {"train", "test"}
    # Markers found in the label images agree with the simulator's.
    err = np.linalg.norm(ds.markers_label_mm - ds.markers_gt_mm, axis=-1)
    assert np.isfinite(err).all() and err.max() < 0.1  # as tests/test_cameras.py bounds it
    assert set(ds.direction_index) <= {-1, 0, 1, 2, 3} and (ds.direction_index >= 0).any()


@pytest.mark.slow
def test_an_interrupted_collection_resumes_to_the_same_dataset(tmp_path, small_dataset, monkeypatch):
    calls = {"n": 0}
    real = collect_mod.iter_sequence

    def crashing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt("simulated crash in the second sequence")
        yield from real(*args, **kwargs)

    monkeypatch.setattr(collect_mod, "iter_sequence", crashing)
    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        collect(out, SMALL, progress=False)
    with pytest.raises(DatasetError, match="incomplete.*resume"):
        load_dataset(out)
    monkeypatch.setattr(collect_mod, "iter_sequence", real)
    collect(out, SMALL, progress=False)
    a, b = load_dataset(out), load_dataset(small_dataset)
    assert a.sha256 == b.sha256
    assert np.array_equal(a.load_image(len(a) - 1), b.load_image(len(b) - 1))
    assert frames_per_sequence(SMALL) < len(a)  # the crash really was mid-dataset


def test_resuming_with_another_config_is_refused(tmp_path, monkeypatch):
    def crash(*a, **k):
        raise KeyboardInterrupt
        yield  # pragma: no cover

    monkeypatch.setattr(collect_mod, "iter_sequence", crash)
    with pytest.raises(KeyboardInterrupt):
        collect(tmp_path / "d", SMALL, progress=False)
    monkeypatch.undo()
    with pytest.raises(DatasetError, match="another config"):
        collect(tmp_path / "d", replace(SMALL, seed=4), progress=False)


def test_damaged_datasets_give_errors_naming_the_file(tmp_path, small_dataset):
    import shutil

    d = tmp_path / "copy"
    shutil.copytree(small_dataset, d)
    (d / "images" / "000005.png").unlink()
    with pytest.raises(DatasetError, match="000005.png"):
        load_dataset(d)
    shutil.rmtree(d)
    shutil.copytree(small_dataset, d)
    text = (d / "labels.csv").read_text()
    (d / "labels.csv").write_text(text[: len(text) // 2])
    with pytest.raises(DatasetError, match="sha256"):
        load_dataset(d)
    with pytest.raises(DatasetError, match="no dataset.json"):
        load_dataset(tmp_path)


def _straight_and_interrupted(data, tmp_path, cfg, monkeypatch):
    """model.pt of a run trained straight through, and of one killed after its first
    epoch (no model.pt yet) and started again."""
    import perception.train as train_mod

    straight = train(data, tmp_path / "straight", cfg, progress=False)
    real_log = train_mod._write_log

    def crash_after_first_epoch(path, rows):
        real_log(path, rows)
        raise KeyboardInterrupt("simulated crash after epoch 1")

    monkeypatch.setattr(train_mod, "_write_log", crash_after_first_epoch)
    with pytest.raises(KeyboardInterrupt):
        train(data, tmp_path / "resumed", cfg, progress=False)
    monkeypatch.setattr(train_mod, "_write_log", real_log)
    assert not (tmp_path / "resumed" / "model.pt").exists()
    return straight, train(data, tmp_path / "resumed", cfg, progress=False)


@pytest.mark.slow
def test_training_writes_weights_logs_and_resumes_to_the_same_result(tmp_path, small_dataset, monkeypatch):
    cfg = TrainConfig(method="B", epochs=2, batch_size=8, num_threads=1)
    straight, resumed = _straight_and_interrupted(small_dataset, tmp_path, cfg, monkeypatch)
    a = torch.load(straight, weights_only=True)
    b = torch.load(resumed, weights_only=True)
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    meta = json.loads(straight.with_suffix(".json").read_text())
    assert meta["method"] == "B" and meta["input_hw"] == [115, 224] and meta["dataset_sha256"]
    assert meta["class_names"] == ["up", "down", "left", "right"]
    assert (tmp_path / "straight" / "loss_curves.png").stat().st_size > 1000
    rows = (tmp_path / "straight" / "log.csv").read_text().splitlines()
    assert len(rows) == 3 and "val_marker_error_mm" in rows[0]


@pytest.mark.slow
def test_training_refuses_another_runs_checkpoint(tmp_path, small_dataset):
    cfg = TrainConfig(method="A", epochs=1, batch_size=8, num_threads=1)
    train(small_dataset, tmp_path / "run", cfg, progress=False)
    with pytest.raises(ValueError, match="another run"):
        train(small_dataset, tmp_path / "run", replace(cfg, learning_rate=0.001), progress=False)


@pytest.mark.slow
def test_simulated_videos_become_a_dataset_with_the_same_labels(tmp_path):
    paths = write_recording(tmp_path / "rec", n_frames=12, seed=5)
    root = import_recording(paths["embedded"], paths["outer"], load_calibration(paths["calibration"]), tmp_path / "ds")
    ds = load_dataset(root)
    truth = np.array(json.loads(paths["ground_truth"].read_text())["markers_mm"])
    assert len(ds) == 12
    err = np.linalg.norm(ds.markers_label_mm - truth, axis=-1)
    # FFV1 is lossless: the video's labels are as exact as the images' (0.1 mm).
    assert np.isfinite(err).all() and err.max() < 0.1, err.max()
    assert np.all(np.isnan(ds.markers_gt_mm))


def test_frame_folders_work_and_mismatched_recordings_are_refused(tmp_path):
    import cv2

    from perception.recordings import iter_frames

    paths = write_recording(tmp_path / "rec", n_frames=6, seed=6)
    for key in ("embedded", "outer"):
        folder = tmp_path / f"{key}_frames"
        folder.mkdir()
        for i, f in enumerate(iter_frames(paths[key])):
            cv2.imwrite(str(folder / f"{i:04d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    (tmp_path / "embedded_frames" / "0005.png").unlink()
    with pytest.raises(DatasetError, match="outer recording has more frames"):
        import_recording(tmp_path / "embedded_frames", tmp_path / "outer_frames",
                         load_calibration(paths["calibration"]), tmp_path / "ds")


def test_loop_collection_records_the_states_controllers_visit(tmp_path):
    cfg = CollectConfig(mode="loop", n_samples=90, seed=2, test_fraction=0.2)
    assert cfg.stride == 2 and frames_per_sequence(cfg) == 45
    assert replace(CollectConfig(), mode="loop").stride == 2 and CollectConfig(frame_stride=3, mode="loop").stride == 3
    ds = load_dataset(collect(tmp_path / "loop", cfg, progress=False))
    assert ds.info["collect_config"]["mode"] == "loop" and len(ds) == 90
    assert all(str(v).startswith("loop:") for v in ds.lighting)
    p = ds.pressure_kpa
    net = np.c_[p[:, 3] - p[:, 2], p[:, 1] - p[:, 0]] / 100.0
    assert np.abs(net).max() > 0.9  # out to the edge of the command square
    err = np.linalg.norm(ds.markers_label_mm - ds.markers_gt_mm, axis=-1)
    assert np.isfinite(err).all() and np.median(err) < 0.05
    # The paper's mode is untouched by the loop mode's existence.
    assert CollectConfig().stride == 4 and CollectConfig().mode == "paper"
    with pytest.raises(ValueError, match="mode"):
        CollectConfig(mode="robot")


def test_a_loop_collection_on_softer_fingers_draws_only_their_stiffness_and_keeps_the_rest(tmp_path):
    from softfinger_env.datagen.collect import loop_sequence_plan

    soft = CollectConfig(mode="loop", stiffness_scale=[0.7, 0.9])
    assert soft.stiffness_scale == (0.7, 0.9) and soft.to_dict()["stiffness_scale"] == (0.7, 0.9)
    # Left out of the stored config while None: datasets made before the option compare equal.
    assert "stiffness_scale" not in CollectConfig(mode="loop").to_dict()
    soft_plans = [loop_sequence_plan(k, 9, 100.0, soft.randomization()) for k in range(40)]
    plain_plans = [loop_sequence_plan(k, 9, 100.0) for k in range(40)]
    drawn, plain = [p[3] for p in soft_plans], [p[3] for p in plain_plans]
    s = np.array([d["stiffness_scale"] for d in drawn])
    assert s.min() >= 0.7 and s.max() <= 0.9 and s.max() - s.min() > 0.15
    assert np.array([d["stiffness_scale"] for d in plain]).max() > 1.0
    # Only the stiffness range changed: the other draws come from the same generator.
    assert [d["tip_payload_g"] for d in drawn] == [d["tip_payload_g"] for d in plain]
    assert [p[0] for p in soft_plans] == [p[0] for p in plain_plans]  # the kinds
    assert [d["push"] for d in drawn] == [d["push"] for d in plain]  # drawn after the stiffness
    assert [p[2].random() for p in soft_plans] == [p[2].random() for p in plain_plans]  # as many draws
    # Stored as a JSON list, read back equal: a finished collection is found finished, another range refused.
    small = replace(soft, n_samples=6, test_fraction=0.0)
    root = collect(tmp_path / "soft", small, progress=False)
    assert load_dataset(root).info["collect_config"]["stiffness_scale"] == [0.7, 0.9]
    assert collect(tmp_path / "soft", small, progress=False) == root
    with pytest.raises(DatasetError, match="another config"):
        collect(tmp_path / "soft", replace(small, stiffness_scale=(0.7, 0.8)), progress=False)
    with pytest.raises(ValueError, match="loop-mode range.*mode='paper'"):
        CollectConfig(stiffness_scale=(0.7, 0.9))
    with pytest.raises(ValueError, match=r"stiffness_scale must be a range \(lo, hi\) with .* got \(0.9, 0.7\)"):
        CollectConfig(mode="loop", stiffness_scale=(0.9, 0.7))
    with pytest.raises(ValueError, match="must be a range"):
        CollectConfig(mode="loop", stiffness_scale=0.8)


def test_collecting_a_finished_dataset_again_says_so_and_changes_nothing(tmp_path, capsys):
    cfg = CollectConfig(n_samples=8, seed=1)
    root = collect(tmp_path / "d", cfg, progress=False)
    before = (root / "dataset.json").read_bytes(), (root / "labels.csv").read_bytes()
    assert collect(tmp_path / "d", cfg, progress=True) == root
    assert "already complete" in capsys.readouterr().out
    assert ((root / "dataset.json").read_bytes(), (root / "labels.csv").read_bytes()) == before
    with pytest.raises(DatasetError, match="another config"):
        collect(tmp_path / "d", replace(cfg, seed=2), progress=False)


@pytest.mark.slow
def test_a_diverging_run_stops_saves_no_nan_model_and_a_damaged_checkpoint_is_named(tmp_path, small_dataset):
    from perception.checkpoint import CheckpointError, load_weights, save_weights
    from perception.model import BendingNet
    from perception.train import TrainingDiverged

    with pytest.raises(TrainingDiverged, match="loss became"):
        train(small_dataset, tmp_path / "lr", TrainConfig(method="B", epochs=2, learning_rate=1e6), progress=False)
    assert not (tmp_path / "lr" / "model.pt").exists()
    net = BendingNet()
    with torch.no_grad():
        net.direction_head.weight[0, 0] = float("nan")
    with pytest.raises(CheckpointError, match="NaN"):
        save_weights(net, {}, tmp_path / "nan.pt")
    good = train(small_dataset, tmp_path / "ok", TrainConfig(method="B", epochs=1), progress=False)
    state = torch.load(good, weights_only=True)
    state["direction_head.bias"][0] = float("inf")
    torch.save(state, good)
    with pytest.raises(CheckpointError, match="NaN or infinite"):
        load_weights(good)
    last = tmp_path / "ok" / "last.pt"
    last.write_bytes(last.read_bytes()[:1000])
    with pytest.raises(ValueError, match="damaged"):
        train(small_dataset, tmp_path / "ok", TrainConfig(method="B", epochs=2), progress=False)


@pytest.mark.slow
def test_training_with_uncertainty_and_augmentation_resumes_to_the_same_model_and_fits_the_novelty(
        tmp_path, small_dataset, monkeypatch):
    from perception.inference import BendingPerception

    cfg = TrainConfig(method="A", epochs=2, batch_size=8, num_threads=1, uncertainty=True, augment=True)
    straight, resumed = _straight_and_interrupted(small_dataset, tmp_path, cfg, monkeypatch)
    a, b = torch.load(straight, weights_only=True), torch.load(resumed, weights_only=True)
    assert set(a) >= {"uncertainty_head.weight", "feature_mean", "feature_precision", "novelty_scale", "marker_spread"}
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    model = BendingPerception.load(straight)
    assert model.has_uncertainty and float(model.net.novelty_scale) > 0
    meta = json.loads(straight.with_suffix(".json").read_text())
    n_train = int((load_dataset(small_dataset).split == "train").sum())
    assert meta["novelty"]["fitted_on_train_samples"] == n_train
    assert "val_uncertainty_rank_corr" in meta["validation_metrics"]
    # The same config without augmentation learns other weights: the augmentation acts.
    plain = train(small_dataset, tmp_path / "plain", TrainConfig(method="A", epochs=2, batch_size=8, num_threads=1,
                                                              uncertainty=True), progress=False)
    assert not torch.equal(torch.load(plain, weights_only=True)["marker_head.weight"], a["marker_head.weight"])


def test_an_older_run_key_resumes_when_the_new_keys_hold_their_defaults():
    from perception.train import _with_defaults

    new = json.loads(json.dumps({"train_config": TrainConfig(method="B", epochs=3).to_dict(), "dataset_sha256": "x"}))
    old = json.loads(json.dumps(new))
    for key in ("uncertainty", "augment"):
        old["train_config"].pop(key)
    old["train_config"]["net"].pop("uncertainty")
    assert old != new and _with_defaults(old) == new
    other = json.loads(json.dumps(old))
    other["train_config"]["epochs"] = 4
    assert _with_defaults(other) != new
    assert _with_defaults(None) is None


@pytest.fixture(scope="module")
def other_small_dataset(tmp_path_factory):
    return collect(tmp_path_factory.mktemp("ds") / "other", replace(SMALL, n_samples=24, seed=4), progress=False)


def test_several_datasets_train_as_one_and_keep_their_own_splits(small_dataset, other_small_dataset):
    one, other = load_dataset(small_dataset), load_dataset(other_small_dataset)
    both = concat_datasets([one, other])
    n = len(one)
    assert len(both) == n + len(other) and both.image_paths == one.image_paths + other.image_paths
    np.testing.assert_array_equal(both.split, np.concatenate([one.split, other.split]))
    np.testing.assert_array_equal(both.markers_gt_mm[n:], other.markers_gt_mm)
    np.testing.assert_array_equal(both.pressure_kpa[n:], other.pressure_kpa)
    # Sequence numbers stay distinct between parts (both collections count from 0).
    assert set(both.sequence[:n]).isdisjoint(both.sequence[n:])
    assert len(set(both.sequence)) == len(set(one.sequence)) + len(set(other.sequence))
    assert [p["sha256"] for p in both.info["parts"]] == [one.sha256, other.sha256]
    assert both.sha256 not in (one.sha256, other.sha256)
    # Each part's finger (training reads the pressure range from them), flat when nested.
    assert both.info["finger_configs"] == [one.info["finger_config"], other.info["finger_config"]]
    nested = concat_datasets([both, replace(one, info={**one.info, "sha256": "another"})])
    assert nested.info["finger_configs"] == [one.info["finger_config"], other.info["finger_config"], one.info["finger_config"]]
    assert concat_datasets([other, one]).sha256 != both.sha256  # the order is part of the run
    assert concat_datasets([one]) is one
    with pytest.raises(ValueError, match="at least one dataset"):
        concat_datasets([])
    with pytest.raises(ValueError, match="the same dataset more than once"):
        concat_datasets([one, other, one])


@pytest.mark.slow
def test_the_command_line_trains_on_several_datasets_and_resumes_only_on_the_same_ones(tmp_path, small_dataset,
                                                                                      other_small_dataset, capsys):
    from agents.cli import main

    args = ["train-perception", "--method", "A", "--epochs", "1", "--batch-size", "8", "--out", str(tmp_path / "run")]
    parts = [load_dataset(small_dataset), load_dataset(other_small_dataset)]
    assert main(args + ["--data", str(small_dataset), str(other_small_dataset)]) == 0
    meta = json.loads((tmp_path / "run" / "model.json").read_text())
    assert [p["sha256"] for p in meta["dataset_parts"]] == [p.sha256 for p in parts]
    assert meta["dataset_collect_config"] == [p.info["collect_config"] for p in parts]
    # Run again: finished, said at once, exit 0.
    assert main(args + ["--data", str(small_dataset), str(other_small_dataset)]) == 0
    assert "already finished" in capsys.readouterr().out
    # The same run folder with another set of datasets is another run.
    with pytest.raises(ValueError, match="another run"):
        train(small_dataset, tmp_path / "run", TrainConfig(method="A", epochs=1, batch_size=8), progress=False)


@pytest.mark.parametrize("method_name", ["A", "B"])
def test_preprocessing_in_threads_gives_each_image_in_its_place(small_dataset, method_name):
    from perception.preprocess import preprocessor
    from perception.train import preprocess_all

    ds = load_dataset(small_dataset)
    method = preprocessor(method_name)
    one_by_one = np.stack([method.compact(ds.load_image(i)) for i in range(len(ds))])
    for workers in (1, 3):
        np.testing.assert_array_equal(preprocess_all(ds, method, workers=workers), one_by_one)


def test_an_atomic_write_never_follows_a_link_planted_under_a_temporary_name(tmp_path):
    """A folder someone sent you may hold `.<name>.tmp` as a link to a file elsewhere:
    the write replaces the target's name in the folder and leaves the linked file alone,
    and a write that fails leaves neither a temporary file nor a changed target."""
    import os

    from perception.files import atomic_file, atomic_write_bytes

    elsewhere = tmp_path / "elsewhere.txt"
    elsewhere.write_text("keep me")
    run = tmp_path / "run"
    run.mkdir()
    (run / ".run.json.tmp").symlink_to(elsewhere)  # the name the writer used up to 0.15.0
    atomic_write_bytes(run / "run.json", b"{}")
    assert elsewhere.read_text() == "keep me" and (run / "run.json").read_bytes() == b"{}"
    assert not (run / "run.json").is_symlink()
    assert (os.stat(run / "run.json").st_mode & 0o777) == 0o666 & ~_umask()
    old_mask = os.umask(0o077)  # set after import: the write follows the mask of its moment
    try:
        atomic_write_bytes(run / "private.json", b"{}")
    finally:
        os.umask(old_mask)
    assert (os.stat(run / "private.json").st_mode & 0o777) == 0o600
    (run / "private.json").unlink()
    with pytest.raises(RuntimeError):
        with atomic_file(run / "run.json") as f:
            f.write(b"half")
            raise RuntimeError("interrupted")
    assert (run / "run.json").read_bytes() == b"{}"
    assert sorted(p.name for p in run.iterdir()) == [".run.json.tmp", "run.json"]  # only the planted link


def _umask() -> int:
    import os

    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_temporaries_left_by_a_killed_write_are_removed_and_links_kept(tmp_path):
    from perception.files import remove_stale_temporaries

    folder = tmp_path / "checkpoints"
    folder.mkdir()
    stale = [folder / ".rl_model_5_steps.zip.0123abcd.tmp", folder / ".rl_model_replay_buffer_5_steps.npz.ff00.tmp"]
    for p in stale:
        p.write_bytes(b"half")
    (folder / ".other.json.99.tmp").write_bytes(b"not ours")
    (tmp_path / "elsewhere").write_text("keep")
    (folder / ".rl_model_link.zip.1.tmp").symlink_to(tmp_path / "elsewhere")
    assert remove_stale_temporaries(folder, "rl_model_*_steps.*") == 2
    assert not any(p.exists() for p in stale)
    assert (folder / ".other.json.99.tmp").exists() and (tmp_path / "elsewhere").read_text() == "keep"
