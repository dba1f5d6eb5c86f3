"""Training the learned segmenter on a small synthetic collection (issue 20, item 1): the
targets, the configuration's checks, the run folder, resuming, and the loader of collections."""

import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import unveiler.training.segmenter as segmenter_training
from unveiler.cli import main
from unveiler.nn.checkpoints import read_metadata
from unveiler.perception import segmentation
from unveiler.perception.learned_segmenter import LearnedSegmenter, SegmenterNetConfig
from unveiler.sim.segmentation_data import load_segmentation_data
from unveiler.training.segmenter import SegmenterTrainConfig, boundary_target, core_target, train_segmenter, true_masks, turn_votes, vote_target

SIZE = 32
TINY = SegmenterTrainConfig(epochs=2, batch_size=4, crop=16, threads=1, network=SegmenterNetConfig(widths=(4, 8)))


def box_scene(rng: np.random.Generator):
    """One example of 1-3 random boxes on a table: heightmap (m), colour, observed cells and the
    visible-instance labels 1..K (a later box hides what it covers)."""
    owner = np.zeros((SIZE, SIZE), np.int16)
    heights = np.zeros((SIZE, SIZE), np.float32)
    color = np.empty((SIZE, SIZE, 3), np.uint8)
    color[:] = rng.integers(0, 256, 3)
    for k in range(1, int(rng.integers(1, 4)) + 1):
        h, w = rng.integers(5, 12, 2)
        r, c = rng.integers(0, SIZE - h), rng.integers(0, SIZE - w)
        owner[r : r + h, c : c + w] = k
        heights[r : r + h, c : c + w] = rng.uniform(0.02, 0.08)
        color[r : r + h, c : c + w] = rng.integers(0, 256, 3)
    labels = np.zeros_like(owner)
    for i, k in enumerate(v for v in np.unique(owner) if v > 0):
        labels[owner == k] = i + 1
    observed = rng.random((SIZE, SIZE)) > 0.05
    return heights, color, observed, labels


def write_collection(folder, shards=3, per_shard=4, seed=0):
    """A collection in the shard format of :mod:`unveiler.sim.segmentation_data`."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for s in range(shards):
        examples = [box_scene(rng) for _ in range(per_shard)]
        np.savez_compressed(
            folder / f"shard-{s:06d}.npz",
            heightmap=np.stack([e[0] for e in examples]).astype(np.float16),
            color=np.stack([e[1] for e in examples]),
            observed=np.stack([e[2] for e in examples]),
            labels=np.stack([e[3] for e in examples]),
            views=np.zeros((per_shard, 4), np.float32),
        )
    return folder


@pytest.fixture(scope="module", autouse=True)
def torch_threads_kept():
    """train_segmenter sets torch's thread count for the process; the other modules keep theirs
    (autouse: set up before the module's training fixture)."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    return write_collection(tmp_path_factory.mktemp("segmentation") / "data")


@pytest.fixture(scope="module")
def trained(collection, tmp_path_factory):
    """A finished two-epoch run: (its folder, train_segmenter's result)."""
    out = tmp_path_factory.mktemp("run")
    return out, train_segmenter([collection], out, TINY, command="unveiler train-segmenter (test)", progress=False)


# -- targets ---------------------------------------------------------------------------------------


LABELS = np.array(
    [
        [1, 1, 2, 2],
        [1, 1, 2, 2],
        [0, 0, 0, 3],
        [-1, -1, 0, 3],
    ],
    np.int16,
)


def test_the_boundary_is_where_another_instance_is_among_the_8_neighbours():
    expected = np.array(
        [
            [0, 1, 1, 0],
            [0, 1, 1, 1],
            [0, 0, 0, 1],
            [0, 0, 0, 0],
        ],
        bool,
    )
    np.testing.assert_array_equal(boundary_target(LABELS), expected)
    diagonal = np.array([[1, 0], [0, 2]], np.int16)  # corners touching count
    np.testing.assert_array_equal(boundary_target(diagonal), [[True, False], [False, True]])
    assert not boundary_target(np.array([[1, -1], [0, 1]], np.int16)).any()  # too-small cells (-1) are no other instance


def test_the_boundary_of_a_batch_is_that_of_each_map():
    batch = np.stack([LABELS, LABELS.T, np.zeros_like(LABELS)])
    np.testing.assert_array_equal(boundary_target(batch), np.stack([boundary_target(m) for m in batch]))


def test_every_instance_has_a_core_and_touching_cores_never_touch():
    labels = np.zeros((12, 12), np.int16)
    labels[1:9, 1:9] = 1  # a wide object: its core is two cells in from every side
    labels[1:9, 9:11] = 2  # a sliver two cells wide beside it: all of it is as deep as it gets
    labels[10, 2:6] = 3  # a sliver one cell wide on the table
    core = core_target(labels)
    wide_core = np.zeros_like(core)
    wide_core[2:8, 2:8] = True
    np.testing.assert_array_equal(core & (labels == 1), wide_core)
    assert core[labels == 2].all() and core[labels == 3].all() and not core[labels == 0].any()
    _, groups = cv2.connectedComponents(core.astype(np.uint8), connectivity=4)
    assert len(np.unique(groups[core])) == 3  # one seed group per instance
    # The map's edge is no outside cell: an object cut by it keeps its core up to the edge.
    edge = np.zeros((6, 6), np.int16)
    edge[:, :4] = 1
    assert core_target(edge)[:, 0].all() and not core_target(edge)[:, 3].any()
    np.testing.assert_array_equal(core_target(np.stack([labels, edge[:1, :1].repeat(12, 0).repeat(12, 1)]))[0], core)


def test_each_instance_cell_votes_for_its_instances_mean_row_column_and_height():
    heights = np.arange(16, dtype=np.float32).reshape(4, 4) / 100
    votes = vote_target(LABELS, heights)
    rows, cols = np.indices(LABELS.shape)
    points = np.stack([rows + votes[0], cols + votes[1], heights + votes[2]])
    for value in (1, 2, 3):
        cells = LABELS == value
        expected = [rows[cells].mean(), cols[cells].mean(), heights[cells].mean()]
        np.testing.assert_allclose(points[:, cells], np.repeat(np.array(expected)[:, None], cells.sum(), 1), atol=1e-6)
    assert not votes[:, LABELS <= 0].any()
    assert not vote_target(np.zeros((3, 3), np.int16), np.zeros((3, 3), np.float32)).any()


@pytest.mark.parametrize("turns", [0, 1, 2, 3])
@pytest.mark.parametrize("flip", [False, True])
def test_turned_votes_are_the_votes_of_the_turned_map(turns, flip):
    rng = np.random.default_rng(turns)
    heights, _, _, labels = box_scene(rng)
    heights = heights[:, :20]  # not square, so a turn moves rows into columns
    labels = labels[:, :20]

    def moved(a):
        a = np.rot90(a, turns)
        return a[:, ::-1] if flip else a

    np.testing.assert_allclose(turn_votes(vote_target(labels, heights), turns, flip), vote_target(moved(labels), moved(heights)), atol=1e-5)


@pytest.mark.parametrize("seed_head", [False, True])
def test_the_vote_loss_is_zero_for_right_votes_and_counts_foreground_cells_only(seed_head):
    config = dataclasses.replace(TINY, network=SegmenterNetConfig(widths=(4, 8), seed_head=seed_head, vote_head=True))
    count = len(config.network.outputs)  # the votes follow the probability maps
    targets = torch.zeros(1, count, 4, 4)
    targets[0, 0, :2, :2] = 1.0
    votes = torch.randn(1, 3, 4, 4)
    logits = torch.zeros(1, count + 3, 4, 4)
    logits[:, count:] = votes
    without = segmenter_training._loss(logits[:, :count], targets, config)
    assert torch.isclose(segmenter_training._loss(logits, targets, config, votes), without)
    off_object = logits.clone()
    off_object[0, count:, 3, 3] += 5.0  # a wrong vote on the table costs nothing
    assert torch.isclose(segmenter_training._loss(off_object, targets, config, votes), without)
    logits[0, count, 0, 0] += 1.0  # a wrong vote on the object does
    assert segmenter_training._loss(logits, targets, config, votes) > without


def test_true_masks_are_the_instances_in_order():
    masks = true_masks(LABELS)
    assert masks.shape == (3, 4, 4) and masks.dtype == np.bool_
    for k in range(3):
        np.testing.assert_array_equal(masks[k], LABELS == k + 1)
    assert true_masks(np.where(LABELS > 0, 0, LABELS)).shape == (0, 4, 4)


# -- configuration ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [
        ("epochs", 0),
        ("batch_size", 0),
        ("crop", 0),
        ("threads", 0),
        ("val_fraction", 0.0),
        ("val_fraction", 1.0),
        ("color_dropout", 1.5),
        ("lr", 0.0),
        ("boundary_weight", -1.0),
        ("boundary_pos_weight", 0.0),
        ("core_weight", -1.0),
    ],
)
def test_bad_training_settings_are_named(field, value):
    with pytest.raises(ValueError, match=field):
        SegmenterTrainConfig(**{field: value})


# -- training ----------------------------------------------------------------------------------------


def test_a_run_writes_its_checkpoints_history_and_state(trained):
    out, result = trained
    assert {p.name for p in out.iterdir()} == {"best.safetensors", "last.safetensors", "history.json", "state.pt"}
    assert [h["epoch"] for h in result["history"]] == [1, 2]
    assert (result["train_examples"], result["val_examples"]) == (8, 4)  # the last of three shards is held out
    assert all(np.isfinite(h["train_loss"]) and set(h["val"]) == {"precision", "recall", "f1"} for h in result["history"])
    history = json.loads((out / "history.json").read_text())
    assert history["command"] == "unveiler train-segmenter (test)" and history["history"] == result["history"]
    last = read_metadata(out / "last.safetensors")
    assert last["kind"] == "segmenter" and last["epoch"] == 2 and last["config"]["widths"] == [4, 8]
    assert read_metadata(out / "best.safetensors")["epoch"] == result["best"]["epoch"]


def test_the_trained_checkpoint_loads_into_the_segmenter_and_segments(trained):
    out, _ = trained
    segmenter = LearnedSegmenter(weights=out / "best.safetensors")
    assert segmenter.config.widths == (4, 8)  # built the way the checkpoint was trained
    heights = np.zeros((100, 100), np.float32)
    heights[20:40, 30:50] = 0.05
    unknown = np.zeros((100, 100), bool)
    unknown[:, :5] = True
    masks = segmenter.segment(heights, np.zeros((100, 100, 3), np.uint8), unknown)
    assert masks.dtype == np.bool_ and masks.shape[1:] == (100, 100)
    assert masks.sum(axis=0).max(initial=0) <= 1 and not (masks & unknown).any()
    assert segmenter.probabilities(heights).shape == (2, 100, 100)


def test_a_network_with_a_core_head_trains_and_seeds_from_its_cores(collection, tmp_path):
    config = dataclasses.replace(TINY, epochs=1, network=SegmenterNetConfig(widths=(4, 8), seed_head=True))
    result = train_segmenter([collection], tmp_path, config, progress=False)
    assert np.isfinite(result["history"][0]["train_loss"])
    assert read_metadata(tmp_path / "best.safetensors")["config"]["seed_head"] is True
    segmenter = LearnedSegmenter(weights=tmp_path / "best.safetensors")
    assert segmenter.config.seed_head and segmenter.config.outputs == ("foreground", "boundary", "core")
    heights = np.zeros((40, 40), np.float32)
    heights[10:20, 10:20] = 0.05
    unknown = np.zeros((40, 40), bool)
    unknown[:, :3] = True
    probs = segmenter.probabilities(heights, None, unknown)
    assert probs.shape == (3, 40, 40) and (probs[2][unknown] == 0).all() and (probs[1][unknown] == 1).all()
    masks = segmenter.segment(heights, None, unknown)
    assert masks.shape[1:] == (40, 40) and not (masks & unknown).any()
    # Seeding from the boundary instead gives what the same maps give without a core head.
    from unveiler.perception.learned_segmenter import instances_from_maps

    boundary_seeded = LearnedSegmenter(weights=tmp_path / "best.safetensors", core_seeds=False).segment(heights, None, unknown)
    expected = instances_from_maps(probs[0], probs[1], 0.5, 0.3, 15, 8, heights=heights)
    assert np.array_equal(boundary_seeded, expected)


def test_a_network_with_a_vote_head_trains_and_merges_on_its_votes(collection, tmp_path, monkeypatch):
    config = dataclasses.replace(TINY, epochs=1, network=SegmenterNetConfig(widths=(4, 8), vote_head=True))
    result = train_segmenter([collection], tmp_path, config, progress=False)
    assert np.isfinite(result["history"][0]["train_loss"])
    assert read_metadata(tmp_path / "best.safetensors")["config"]["vote_head"] is True
    segmenter = LearnedSegmenter(weights=tmp_path / "best.safetensors")
    assert segmenter.config.vote_head and segmenter.config.outputs == ("foreground", "boundary")
    heights = np.zeros((40, 40), np.float32)
    heights[10:20, 10:20] = 0.05
    probs, votes = segmenter.maps(heights)
    assert probs.shape == (2, 40, 40) and votes is not None and votes.shape == (3, 40, 40)
    # One body split in two by a band of boundary, every cell voting for its middle: one
    # object with the vote agreement, two without it (None, or 0 on a command line).
    fg = np.full((40, 40), 0.05, np.float32)
    bd = np.full((40, 40), 0.05, np.float32)
    fg[10:30, 5:35], bd[10:30, 19:21] = 0.95, 0.95
    rows, cols = np.indices((40, 40))
    agreeing = np.stack([19.5 - rows, 19.5 - cols, np.zeros((40, 40))]).astype(np.float32) * (fg > 0.5)
    monkeypatch.setattr(LearnedSegmenter, "maps", lambda self, h, c=None, u=None: (np.stack([fg, bd]), agreeing))
    assert len(LearnedSegmenter(weights=tmp_path / "best.safetensors").segment(heights)) == 1
    for off in (None, 0):
        assert len(LearnedSegmenter(weights=tmp_path / "best.safetensors", vote_merge_px=off).segment(heights)) == 2


def test_a_run_written_before_the_vote_head_still_resumes():
    old = {"config": {"epochs": 3, "network": {"name": "small", "seed_head": False}}, "data": ["d"]}
    filled = segmenter_training._with_later_defaults(old)
    assert filled["config"]["vote_weight"] == 1.0 and filled["config"]["network"]["vote_head"] is False
    assert filled["config"]["epochs"] == 3 and filled["data"] == ["d"]
    assert segmenter_training._with_later_defaults(filled) == filled


def test_a_checkpoint_without_a_core_head_loads_as_before(trained):
    out, _ = trained
    assert "seed_head" not in read_metadata(out / "best.safetensors")["config"] or not read_metadata(out / "best.safetensors")["config"]["seed_head"]
    assert not LearnedSegmenter(weights=out / "best.safetensors").config.seed_head


def test_a_rerun_of_a_finished_run_trains_no_further(trained, collection):
    out, result = trained
    before = {name: (out / name).read_bytes() for name in ("last.safetensors", "best.safetensors", "history.json")}
    again = train_segmenter([collection], out, TINY, command="unveiler train-segmenter (test)", progress=False)
    assert again["history"] == result["history"]
    assert {name: (out / name).read_bytes() for name in before} == before


@pytest.mark.parametrize(
    "change",
    [{"lr": 1e-3}, {"seed": 1}, {"network": SegmenterNetConfig(widths=(4, 4))}],
    ids=["lr", "seed", "network"],
)
def test_a_rerun_with_other_settings_is_refused(trained, collection, change):
    out, _ = trained
    with pytest.raises(ValueError, match="other settings"):
        train_segmenter([collection], out, dataclasses.replace(TINY, **change), progress=False)


def test_a_rerun_on_other_data_is_refused(trained, tmp_path):
    out, _ = trained
    with pytest.raises(ValueError, match="other settings"):
        train_segmenter([write_collection(tmp_path / "other", seed=5)], out, TINY, progress=False)


def test_an_interrupted_run_resumes_to_the_same_weights(collection, trained, tmp_path, monkeypatch):
    out, result = trained
    evaluate = segmenter_training.evaluate_instances
    calls = []

    def interrupted_in_epoch_2(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return evaluate(*args, **kwargs)

    monkeypatch.setattr(segmenter_training, "evaluate_instances", interrupted_in_epoch_2)
    with pytest.raises(KeyboardInterrupt):
        train_segmenter([collection], tmp_path, TINY, progress=False)
    assert [h["epoch"] for h in json.loads((tmp_path / "history.json").read_text())["history"]] == [1]
    monkeypatch.setattr(segmenter_training, "evaluate_instances", evaluate)
    resumed = train_segmenter([collection], tmp_path, TINY, progress=False)
    assert [h["train_loss"] for h in resumed["history"]] == [h["train_loss"] for h in result["history"]]
    weights, reference = load_file(str(tmp_path / "last.safetensors")), load_file(str(out / "last.safetensors"))
    assert weights.keys() == reference.keys() and all((weights[k] == reference[k]).all() for k in weights)


def test_a_rerun_with_more_epochs_is_refused_but_other_threads_resume(collection, tmp_path):
    first = train_segmenter([collection], tmp_path, TINY, progress=False)
    with pytest.raises(ValueError, match=r"other settings \(epochs\).*learning-rate schedule"):
        train_segmenter([collection], tmp_path, dataclasses.replace(TINY, epochs=3), progress=False)
    again = train_segmenter([collection], tmp_path, dataclasses.replace(TINY, threads=TINY.threads + 1), progress=False)
    assert again["history"] == first["history"]


def test_training_needs_shards_for_both_splits(tmp_path):
    one = write_collection(tmp_path / "one", shards=1)
    with pytest.raises(ValueError, match="needs examples in both splits"):
        train_segmenter([one], tmp_path / "out", TINY, progress=False)


def test_the_command_line_trains_and_reports(collection, tmp_path, capsys):
    tiny = ["--epochs", "1", "--batch-size", "4", "--crop", "16", "--threads", "1", "--widths", "4", "8"]
    assert main(["train-segmenter", "--data", str(collection), *tiny, "--out", str(tmp_path / "run")]) == 0
    assert "best epoch 1" in capsys.readouterr().out and (tmp_path / "run" / "best.safetensors").is_file()
    assert main(["train-segmenter", "--data", str(tmp_path / "empty"), *tiny, "--out", str(tmp_path / "run2")]) == 2
    assert "no segmentation shards" in capsys.readouterr().err


def test_the_train_segmenter_help_lists_its_settings(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["train-segmenter", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert all(flag in text for flag in ("--data", "--out", "--epochs", "--crop", "--widths", "--height-scale", "--color-dropout"))


# -- loading collections ------------------------------------------------------------------------------------


def test_a_collection_loads_with_each_examples_shard(collection):
    data = load_segmentation_data(collection)
    assert data["heightmap"].shape == (12, SIZE, SIZE) and data["heightmap"].dtype == np.float16
    assert data["color"].shape == (12, SIZE, SIZE, 3) and data["labels"].dtype == np.int16 and data["views"].shape == (12, 4)
    np.testing.assert_array_equal(data["shard_index"], np.repeat([0, 1, 2], 4))
    assert data["skipped"] == []


def test_a_damaged_shard_is_skipped_and_named(collection, tmp_path):
    folder = tmp_path / "data"
    folder.mkdir()
    for path in collection.glob("shard-*.npz"):
        (folder / path.name).write_bytes(path.read_bytes())
    (folder / "shard-000001.npz").write_bytes(b"garbage bytes, not a shard" * 8)
    np.savez_compressed(folder / "shard-000003.npz", **{k: np.zeros((0,)) for k in ("heightmap", "color", "observed", "labels", "views")})
    data = load_segmentation_data(folder)
    assert len(data["skipped"]) == 1 and data["skipped"][0].startswith("shard-000001.npz")
    np.testing.assert_array_equal(data["shard_index"], np.repeat([0, 2], 4))  # and the empty shard adds nothing


@pytest.mark.parametrize("damage", ["truncated", "bad CRC"])
def test_a_cut_off_or_corrupted_shard_is_skipped(collection, tmp_path, damage):
    folder = tmp_path / "data"
    folder.mkdir()
    for path in collection.glob("shard-*.npz"):
        (folder / path.name).write_bytes(path.read_bytes())
    data = bytearray((folder / "shard-000002.npz").read_bytes())
    if damage == "truncated":
        data = data[: len(data) // 2]
    else:
        data[200:260] = bytes(60)
    (folder / "shard-000002.npz").write_bytes(bytes(data))
    loaded = load_segmentation_data(folder)
    assert [s.split(":")[0] for s in loaded["skipped"]] == ["shard-000002.npz"]


def test_a_folder_without_shards_is_a_file_not_found_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no segmentation shards"):
        load_segmentation_data(tmp_path)


def test_a_gap_takes_the_label_its_filled_height_came_from():
    from unveiler.perception.segmentation import segmentation_input
    from unveiler.training.segmenter import fill_label_gaps

    heights = np.zeros((12, 12), np.float32)
    labels = np.zeros((12, 12), np.int16)
    heights[2:10, 2:6], labels[2:10, 2:6] = 0.08, 1  # a tall object whose right edge has a one-cell gap
    observed = np.ones((12, 12), bool)
    observed[4:7, 5] = False  # the gap: its nearest cells are the object (left) and the table (right)
    labels[~observed] = 0
    filled, unknown = segmentation_input(np.where(observed, heights, 0), observed)
    assert not unknown.any() and np.allclose(filled[4:7, 5], 0.08)  # the fill takes the tallest nearest cell
    out = fill_label_gaps(labels, np.where(observed, heights, 0), observed, unknown)
    assert (out[4:7, 5] == 1).all() and (out[observed] == labels[observed]).all()


def test_a_gap_wider_than_the_closing_stays_unknown_and_unlabelled():
    from unveiler.perception.segmentation import segmentation_input
    from unveiler.training.segmenter import fill_label_gaps

    observed = np.ones((12, 12), bool)
    observed[3:9, 3:9] = False  # an occlusion shadow, not a sampling gap
    labels = np.zeros((12, 12), np.int16)
    labels[0:3, :] = 2
    heights = np.where(labels > 0, 0.05, 0.0).astype(np.float32)
    _, unknown = segmentation_input(heights, observed)
    assert unknown[4:8, 4:8].all()
    out = fill_label_gaps(labels, heights, observed, unknown)
    assert (out[unknown] == 0).all()


def test_held_out_scores_are_those_of_the_held_out_views_with_the_shipped_post_processing(collection, trained, tmp_path):
    weights = str(trained[0] / "best.safetensors")
    result = segmenter_training.held_out_scores([weights], [collection], 0.1, whole=[collection])
    held, whole = [r for r in result["rows"] if r["camera"] == "all"]
    assert held["views"] == 4 and whole["views"] == 12, "the last of 3 shards is held out; a --whole collection counts every view"
    data = segmenter_training.load_training_data([collection])
    segmenter = LearnedSegmenter(weights=weights)
    matched = predicted = true = 0
    for i in np.flatnonzero(data["shard"][:, 1] == 2):
        score = segmentation.mask_precision_recall(segmenter.segment(data["heights"][i], data["color"][i], data["unknown"][i]), true_masks(data["labels"][i]))
        matched, predicted, true = matched + score["true_positives"], predicted + score["predicted"], true + score["true"]
    assert held["true"] == true and held[weights]["matched"] == matched and held[weights]["predicted"] == predicted
    assert held[weights]["recall"] == pytest.approx(matched / true)
    assert [r["camera"] for r in result["rows"]] == ["rig", "all", "rig", "all"]


def test_the_segmenter_validation_command_writes_its_table(collection, trained, tmp_path, capsys):
    weights = str(trained[0] / "best.safetensors")
    out = tmp_path / "validation.md"
    assert main(["segmenter-validation", "--weights", weights, "--data", str(collection), "--out", str(out)]) == 0
    text = out.read_text()
    assert "segmenter-validation --weights" in text and f"{weights} P / R" in text and "| data | all | 4 |" in text
    assert json.loads(out.with_suffix(".json").read_text())["weights"] == [weights]
    assert main(["segmenter-validation", "--weights", weights]) == 2
    assert "--data" in capsys.readouterr().err
    assert main(["segmenter-validation", "--weights", weights, "--data", str(collection), "--val-fraction", "1.5"]) == 2


def test_held_out_scores_compare_post_processing_options_on_the_same_views(collection, trained):
    weights = str(trained[0] / "best.safetensors")
    loose = f"{weights}[fg_threshold=0.01,boundary_threshold=0.99,min_seed_px=1,min_area_px=1]"  # nearly every cell an object's
    strict = f"{weights}[min_seed_px=100000]"  # no seed group is that large: no objects at all
    result = segmenter_training.held_out_scores([loose, strict], [collection])
    pooled = result["rows"][-1]
    assert result["weights"] == [loose, strict]
    assert pooled[strict]["predicted"] == 0 and pooled[strict]["recall"] == 0.0
    assert pooled[loose]["predicted"] > 0
    with pytest.raises(ValueError, match="no_such_option"):
        segmenter_training.held_out_scores([f"{weights}[no_such_option=1]"], [collection])
