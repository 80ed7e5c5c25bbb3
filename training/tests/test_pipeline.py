"""Train, export and infer end to end on the tiny corpus: the exported graphs
equal PyTorch, inference writes a BVH the Rust side reads, and bad input
(missing files, damaged checkpoints, untrained runs) fails clearly."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jsonschema
import numpy as np
import onnx
import onnxruntime
import pytest
import torch

from recell_train import data as data_module
from recell_train import recell
from recell_train.card import reading_line
from recell_train.data import DataError
from recell_train.diagnose import ARM_JOINTS, BANDS_HZ, study_bands, study_model
from recell_train.epochs import main as epochs_main
from recell_train.evaluate import evaluate_speech
from recell_train.evaluate import main as evaluate_main
from recell_train.export import FREE_RUNNING_TOLERANCE, PARITY_TOLERANCE, export, parity
from recell_train.infer import main as infer_main
from recell_train.reference import Trained, generate
from recell_train.settings import ARM_CHAIN, TrainConfig
from recell_train.train import Run, add_transcript_flag, arm_motion, epoch_weights_path, model_input
from recell_train.train import main as train_main

TINY = ["ae_epochs=1", "recell_epochs=2", "zeroing_epochs=1", "recell_batch=32", "sequences_per_epoch=256"]
SPEECH = Path(__file__).resolve().parents[2] / "tests" / "data" / "speech"


@pytest.fixture(scope="module")
def run(tiny_corpus, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run")
    train_main(["--data", str(tiny_corpus), "--out", str(out), "--set", *TINY])
    return out


@pytest.fixture(scope="module")
def bundle(run, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bundle") / "tiny"
    features = add_transcript_flag(np.load(next((run / "arrays" / "val").glob("*.speech.npy"))))
    return export(run, out, parity_features=features)


def test_bands_scores_the_model_and_the_linear_baseline_in_every_band(run, bundle):
    result = study_bands(bundle, run / "arrays", limit=2, fit_clips=4)
    rows = result["bands"]
    assert [tuple(row["band_hz"]) for row in rows] == list(BANDS_HZ)
    assert result["channels"] == 3 * len(ARM_JOINTS)  # a rotation vector per joint
    assert sum(row["truth_share"] for row in rows) == pytest.approx(1.0, abs=1e-3)
    for row in rows:
        assert row["model_power_ratio"] >= 0 and np.isfinite(row["model_power_ratio"])
        assert row["model_explained"] <= 1 and row["linear_explained"] <= 1


def test_a_constant_latent_decodes_to_a_standing_pose(bundle):
    """Away from the ends, where fewer windows overlap and the smoothing reaches past them."""
    trained = Trained.load(bundle / "weights.pt")
    latent_width = trained.weights["config"]["latent"]
    _, poses = trained.output(torch.full((40, latent_width), 0.3))
    assert len(poses) == 40 + 2  # a latent per three frames, one step apart
    inner = poses[8:-8]
    np.testing.assert_allclose(inner, np.broadcast_to(inner[0], inner.shape), atol=1e-4)


def test_the_model_study_reports_every_speed_beside_the_auto_encoded_truth(tiny_corpus, bundle):
    result = study_model(bundle, tiny_corpus, limit=1)
    speeds = result["wrist_speed_cm_s"]
    assert set(speeds) == {"ground_truth", "auto_encoded", "free_running", "teacher_forced", "audio_only", "silence"}
    assert all(np.isfinite(value) and value >= 0 for value in speeds.values())
    assert speeds["ground_truth"] > 0


def test_training_logs_every_epoch_and_plots(run):
    records = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [(r["stage"], r["epoch"]) for r in records] == [("ae", 1), ("recell", 1), ("recell", 2)]
    assert all(np.isfinite(r["train_loss"]) and np.isfinite(r["val_loss"]) for r in records)
    assert (run / "loss.png").stat().st_size > 0
    assert json.loads((run / "config.json").read_text())["recell_epochs"] == 2


def test_arm_motion_counts_what_the_output_moves_on_the_arm_columns_only():
    steps, arm, other = 300, [0], [1]
    frames = np.arange(steps + 2) * 0.01  # a ramp of 0.01 a frame on the arm column
    windows = np.stack([frames[k : k + 3] for k in range(steps)])[:, :, None].repeat(2, axis=2)
    # The other column's decodings disagree by +-0.1 from step to step; each frame's three still average to 0.5.
    sign = (-1.0) ** np.arange(steps)[:, None]
    windows[:, :, 1] = 0.5 + 0.1 * sign * np.array([1.0, 2.0, 1.0])
    assert arm_motion(windows[None], arm) == pytest.approx(0.01, rel=1e-4)
    assert np.abs(np.diff(windows[:, 1, 1])).mean() == pytest.approx(0.4)  # what a step's middle pose shows
    assert arm_motion(windows[None], other) < 0.01  # the ends only, where fewer decodings overlap


def test_training_keeps_the_epoch_the_free_running_check_chose(run):
    """Each ReCell epoch is run freely on the held-out clips; the weights kept are those of the
    lowest free-running MSE among the epochs that move enough, else of the one that moves most."""
    records = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    checked = [r for r in records if r["stage"] == "recell"]
    assert all(r["free_mse"] > 0 and r["motion_ratio"] > 0 for r in checked)
    least = json.loads((run / "config.json").read_text())["selection_motion_ratio"]
    moving = [r for r in checked if r["motion_ratio"] >= least]
    expected = min(moving, key=lambda r: r["free_mse"]) if moving else max(checked, key=lambda r: r["motion_ratio"])
    provenance = Trained.load(run / "weights.pt").weights["provenance"]
    assert provenance["selected_epoch"]["epoch"] == expected["epoch"]
    ae_losses = [r["val_loss"] for r in records if r["stage"] == "ae"]
    assert provenance["selected_ae_epoch"] == 1 + int(np.argmin(ae_losses))


def test_any_saved_epoch_can_be_bundled_in_place_of_the_kept_one(run, tmp_path):
    """Every ReCell epoch's weights are saved; `export --epoch N` bundles N's and says so, with the
    run's auto-encoder and codec; an epoch the run did not save is refused, naming those it did."""
    kept = Trained.load(run / "weights.pt")
    other = 3 - kept.weights["provenance"]["selected_epoch"]["epoch"]  # the tiny run has epochs 1 and 2
    bundle = export(run, tmp_path / "other", epoch=other)
    chosen = Trained.load(bundle / "weights.pt")
    saved = torch.load(epoch_weights_path(run, other))
    assert all(torch.equal(value, saved[name]) for name, value in chosen.recell.state_dict().items())
    assert not all(torch.equal(value, saved[name]) for name, value in kept.recell.state_dict().items())
    assert all(torch.equal(value, kept.ae.state_dict()[name]) for name, value in chosen.ae.state_dict().items())
    assert chosen.weights["provenance"]["selected_epoch"] == {"epoch": other, "chosen_after_the_run": True}
    with pytest.raises(DataError, match="--epoch 7: .* saved no such epoch .*01, 02"):
        export(run, tmp_path / "missing", epoch=7)


def test_training_is_deterministic(tiny_corpus, run, tmp_path):
    train_main(["--data", str(run / "arrays"), "--out", str(tmp_path), "--set", *TINY])
    first, second = Trained.load(run / "weights.pt"), Trained.load(tmp_path / "weights.pt")
    for name, value in first.recell.state_dict().items():
        assert np.array_equal(value.numpy(), second.recell.state_dict()[name].numpy()), name


def test_a_run_can_start_from_another_runs_auto_encoder(run, tmp_path):
    out = tmp_path / "recell-only"
    train_main(["--data", str(run / "arrays"), "--out", str(out), "--ae-from", str(run), "--set", *TINY])
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [(r["stage"], r["epoch"]) for r in records] == [("recell", 1), ("recell", 2)]
    # A run given the arrays themselves (no arrays/ of its own) hands its auto-encoder on too.
    third = tmp_path / "from-the-recell-only-run"
    train_main(["--data", str(run / "arrays"), "--out", str(third), "--ae-from", str(out), "--set", *TINY])
    first = Trained.load(run / "weights.pt")
    for later in (Trained.load(out / "weights.pt"), Trained.load(third / "weights.pt")):
        for name, value in first.ae.state_dict().items():
            assert np.array_equal(value.numpy(), later.ae.state_dict()[name].numpy()), name
        assert later.weights["provenance"]["selected_ae_epoch"] == first.weights["provenance"]["selected_ae_epoch"]


def loss_runs(run: Path, tmp_path: Path, **weights) -> tuple[Run, Run, torch.Tensor]:
    """A run with the paper's loss, one with `weights` and the trained auto-encoder of `run` (which the
    added losses decode through), and the target latents of four training sub-sequences of 10 frames."""
    corpus = data_module.load(run / "arrays")
    plain = Run(tmp_path / "plain", corpus, TrainConfig())
    weighted = Run(tmp_path / "weighted", corpus, TrainConfig(**weights))
    weighted.ae.load_state_dict(Trained.load(run / "weights.pt").ae.state_dict())
    _, latents, _, _ = weighted.sequences("trn")
    return plain, weighted, torch.stack([z[:10] for z in latents[:4]])


def test_the_arm_loss_adds_the_squared_loss_of_the_decoded_arm_channels(run, tmp_path):
    """`arm_loss_weight` adds, to the latents' loss, its weight times the same loss on the arm chain's
    channels of the poses both latents decode to, and nothing when the prediction is right."""
    plain, weighted, target = loss_runs(run, tmp_path, arm_loss_weight=5.0)
    channels = weighted.corpus.manifest["pose_channels"]
    arm_joints = {channels[k].split(".")[0] for k in weighted.codec.kept[weighted.arm_columns]}
    others = {channels[k].split(".")[0] for k in np.delete(weighted.codec.kept, weighted.arm_columns)}
    assert arm_joints and arm_joints <= set(ARM_CHAIN) and not others & set(ARM_CHAIN)
    predicted = target + 0.05 * torch.randn_like(target)
    with torch.no_grad():
        decoded = [weighted.ae.decode(z)[:, :, 1, weighted.arm_columns] for z in (predicted, target)]
        added = weighted.loss(predicted, target) - plain.loss(predicted, target)
        assert float(added) > 0
        assert torch.isclose(added, 5.0 * weighted.squared_with_differences(*decoded))
        assert float(weighted.loss(target, target)) == 0.0


def test_the_speed_loss_asks_how_fast_each_arm_moves_not_which_way(run, tmp_path):
    """`speed_loss_weight` adds its weight times the squared error of each arm's speed (the length of its
    chain's frame difference) in the decoded poses; a step one way and the same step back are one speed."""
    plain, weighted, target = loss_runs(run, tmp_path, speed_loss_weight=2.0)
    channels = weighted.corpus.manifest["pose_channels"]
    left, right = weighted.arm_sides
    assert sorted(left + right) == sorted(weighted.arm_columns)
    for side, columns in zip("lr", (left, right), strict=True):
        assert columns and all(channels[weighted.codec.kept[i]].startswith(f"b_{side}_") for i in columns)
    rest = torch.rand(1, 1, weighted.codec.width)
    step = torch.zeros(weighted.codec.width)
    step[left] = torch.randn(len(left))
    there, back = (torch.cat([rest, rest + sign * step], dim=1) for sign in (1, -1))
    speeds = weighted.arm_speeds(there)
    assert torch.equal(speeds, weighted.arm_speeds(back))
    assert torch.isclose(speeds[0, 0, 0], step[left].norm(), rtol=1e-5)
    assert float(speeds[0, 0, 1]) < 1e-3  # the right arm stood still
    predicted = target + 0.05 * torch.randn_like(target)
    with torch.no_grad():
        decoded = [weighted.arm_speeds(weighted.ae.decode(z)[:, :, 1]) for z in (predicted, target)]
        added = weighted.loss(predicted, target) - plain.loss(predicted, target)
        assert float(added) > 0
        assert torch.isclose(added, 2.0 * torch.nn.functional.mse_loss(*decoded))
        assert float(weighted.loss(target, target)) == 0.0


def test_the_speed_distribution_loss_asks_how_often_the_arms_move_fast_not_when(run, tmp_path):
    """`speed_distribution_loss_weight` adds its weight times the squared distance of the sorted arm speeds
    of prediction and truth over the batch: nothing for the truth's own sub-sequences in another order,
    something for the same motion slowed down."""
    plain, weighted, target = loss_runs(run, tmp_path, speed_distribution_loss_weight=3.0)
    assert len(target) > 1
    shuffled = target.roll(1, dims=0)
    with torch.no_grad():
        added = weighted.loss(shuffled, target) - plain.loss(shuffled, target)
        assert float(plain.loss(shuffled, target)) > 0
        assert abs(float(added)) < 1e-6
        middle = target.mean(dim=1, keepdim=True)
        slowed = middle + 0.3 * (target - middle)
        added = weighted.loss(slowed, target) - plain.loss(slowed, target)
        speeds = [weighted.arm_speeds(weighted.ae.decode(z)[:, :, 1]).flatten() for z in (slowed, target)]
        assert float(speeds[0].mean()) < float(speeds[1].mean())
        expected = torch.nn.functional.mse_loss(*(s.sort().values for s in speeds))
        assert float(added) > 0
        assert torch.isclose(added, 3.0 * expected, rtol=1e-4)


def test_recell_trained_with_the_arm_loss_leaves_the_auto_encoder_as_it_was(run, tmp_path):
    out = tmp_path / "arms"
    arms = ["arm_loss_weight=5"]
    train_main(["--data", str(run / "arrays"), "--out", str(out), "--ae-from", str(run), "--set", *TINY, *arms])
    first, later = Trained.load(run / "weights.pt"), Trained.load(out / "weights.pt")
    for name, value in first.ae.state_dict().items():
        assert np.array_equal(value.numpy(), later.ae.state_dict()[name].numpy()), name
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["train_loss"]) for r in records)


def test_an_auto_encoder_from_other_data_is_refused(run, tiny_corpus, tmp_path):
    other = tmp_path / "other-run"
    shutil.copytree(run, other)
    state = torch.load(other / "checkpoint.pt", weights_only=False)
    state["data_manifest"]["fps"] = 25
    torch.save(state, other / "checkpoint.pt")
    with pytest.raises(SystemExit, match="trained on other data"):
        train_main(["--data", str(run / "arrays"), "--out", str(tmp_path / "new"), "--ae-from", str(other)])


def test_bundle_graphs_equal_pytorch(bundle, run):
    trained = Trained.load(bundle / "weights.pt")
    features = add_transcript_flag(np.load(next((run / "arrays" / "trn").glob("*.speech.npy"))))
    result = parity(trained, bundle, features)
    assert result["same_inputs"] < PARITY_TOLERANCE
    assert result["free_running"] < FREE_RUNNING_TOLERANCE
    ops = [n.op_type for n in onnx.load(str(bundle / "step.onnx")).graph.node]
    # Two recurrences of 31 steps, each step one product with the recurrent weights.
    assert "GRU" not in ops and ops.count("MatMul") + ops.count("Gemm") >= 2 * 31


def test_step_graph_batches(bundle):
    """Sessions stepped together in one batch get what each gets alone."""
    session = onnxruntime.InferenceSession(str(bundle / "step.onnx"))
    rng = np.random.default_rng(0)
    spec = json.loads((bundle / "bundle.json").read_text())["graphs"]["step"]["inputs"]
    batch = {s["name"]: rng.standard_normal((5, *s["shape"][1:])).astype(np.float32) for s in spec}
    together = session.run(None, batch)[0]
    for i in range(5):
        alone = session.run(None, {name: value[i : i + 1] for name, value in batch.items()})[0]
        assert np.abs(alone[0] - together[i]).max() < 1e-6


def test_bundle_json_describes_the_graphs(bundle):
    description = json.loads((bundle / "bundle.json").read_text())
    schema = json.loads((Path(__file__).resolve().parents[1] / "bundle.schema.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(description, schema, cls=jsonschema.Draft202012Validator)
    assert description["format_version"] == 1
    width = description["input"]["width"]
    assert description["graphs"]["frame_encoder"]["inputs"][0]["shape"] == ["batch", width]
    kept = len(description["pose"]["kept_channels"])
    assert description["graphs"]["decoder"]["outputs"][0]["shape"] == ["batch", 3, kept]
    assert len(description["pose"]["channels"]) == 3 + 3 * 83
    for graph in description["graphs"].values():
        model = onnx.load(str(bundle / graph["file"]))
        assert [i.name for i in model.graph.input] == [i["name"] for i in graph["inputs"]]


def test_infer_writes_a_bvh_and_golden_files(bundle, tmp_path):
    out = tmp_path / "mary.bvh"
    golden = tmp_path / "golden"
    infer_main(
        [
            "--bundle",
            str(bundle),
            str(SPEECH / "mary.wav"),
            "--words",
            str(SPEECH / "mary.TextGrid"),
            "-o",
            str(out),
            "--golden",
            str(golden),
        ]
    )
    info = recell.run("bvh-info", out)
    assert "joints: 83" in info and "frames: 56" in info
    poses = np.load(golden / "poses.npy")
    assert poses.shape == (56, 3 + 3 * 83)
    assert np.load(golden / "latents.npy").shape == (54, 60)
    features = np.load(golden / "features.npy")
    assert features[:, -1].min() == 1.0, "a transcript was supplied"
    # The golden poses are what generate() gives for the golden features.
    again = generate(Trained.load(bundle / "weights.pt"), features)
    assert np.abs(again.poses - poses).max() < 1e-5


def test_infer_without_words_clears_the_transcript_flag(bundle, tmp_path):
    infer_main(
        ["--bundle", str(bundle), str(SPEECH / "bobby.wav"), "-o", str(tmp_path / "b.bvh"), "--golden", str(tmp_path)]
    )
    features = np.load(tmp_path / "features.npy")
    assert features[:, -1].max() == 0.0 and not features[:, 26:].any()


def test_clips_without_a_transcript_train_with_the_flag_cleared(run, tiny_corpus):
    """The corpus's real-voice clips (an empty TSV) are speech without a transcript, not a
    transcript in which the speaker says nothing."""
    corpus = data_module.load(run / "arrays")
    for clip in corpus.clips:
        transcribed = (tiny_corpus / clip.split / "tsv" / f"{clip.name}.tsv").read_text() != ""
        flag = model_input(clip, corpus.mfcc_columns)[:, -1]
        assert np.all(flag == (1.0 if transcribed else 0.0)), clip.name
    assert {bool(clip.speech[:, corpus.mfcc_columns :].any()) for clip in corpus.clips} == {True, False}


def test_channel_augmentation_colours_each_training_sub_sequence_with_one_constant_offset(run, tmp_path):
    """`channel_augmentation` adds to MFCC 1.. a constant per sub-sequence (a microphone's colouring
    of the voice); the level (c0), the text columns and validation batches are left as they are."""
    corpus = data_module.load(run / "arrays")
    columns = corpus.mfcc_columns
    training = Run(tmp_path, corpus, TrainConfig(channel_augmentation=0.5, no_transcript_share=0.0))
    features, latents, _, starts = training.sequences("trn")
    chosen = starts[:64]
    plain, _, _ = training.batch(features, latents, chosen, augment=False)
    coloured, _, _ = training.batch(features, latents, chosen, augment=True)
    offsets = (coloured - plain).numpy()
    assert np.all(offsets[:, :, 0] == 0.0) and np.all(offsets[:, :, columns:] == 0.0)
    assert np.allclose(offsets, offsets[:, :1], atol=1e-4), "one offset for all frames of a sub-sequence"
    spread = offsets[:, 0, 1:columns] / training.mfcc_std[1:]
    assert 0.4 < spread.std() < 0.6
    assert not np.allclose(offsets[0], offsets[1]), "each sub-sequence draws its own"


def test_level_contrast_augmentation_flattens_each_sub_sequence_level_about_its_own_mean(run, tmp_path):
    """`level_contrast_augmentation` shrinks c0's swings about each sub-sequence's mean by one factor
    per sub-sequence, drawn from [1 - a, 1]; the padding, the other columns and validation batches
    are left as they are."""
    corpus = data_module.load(run / "arrays")
    training = Run(tmp_path, corpus, TrainConfig(level_contrast_augmentation=0.6, no_transcript_share=0.0))
    features, latents, _, starts = training.sequences("trn")
    chosen = starts[:64]
    plain, _, _ = training.batch(features, latents, chosen, augment=False)
    flattened, _, _ = training.batch(features, latents, chosen, augment=True)
    assert torch.equal(flattened[:, :, 1:], plain[:, :, 1:])
    level, flat = plain[:, :, 0].numpy(), flattened[:, :, 0].numpy()
    padding = level == 0.0
    assert padding.any(), "the first sub-sequences reach into the clip's padding"
    assert np.all(flat[padding] == 0.0)
    factors = []
    for original, changed, pad in zip(level, flat, padding, strict=True):
        inside = original[~pad]
        swing = inside - inside.mean()
        if not swing.any():  # a window in the TTS pauses' digital silence (c0 at its floor) has none
            assert np.array_equal(changed, original)
            continue
        factor = float(np.dot(changed[~pad] - inside.mean(), swing) / np.dot(swing, swing))
        assert np.allclose(changed[~pad], inside.mean() + factor * swing, atol=1e-3), "one factor per sub-sequence"
        factors.append(factor)
    assert 0.4 <= min(factors) < max(factors) <= 1.0


def test_missing_clip_files_are_named(tiny_corpus, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(tiny_corpus, broken)
    next((broken / "trn" / "bvh").glob("*.bvh")).unlink()
    with pytest.raises(SystemExit, match="is missing trn/bvh/"):
        train_main(["--data", str(broken), "--out", str(tmp_path / "run"), "--set", *TINY])


def test_mismatched_arrays_are_named(run, tmp_path):
    arrays = tmp_path / "arrays"
    shutil.copytree(run / "arrays", arrays)
    victim = next((arrays / "trn").glob("*.pose.npy"))
    np.save(victim, np.load(victim)[:-5])
    with pytest.raises(SystemExit, match="do not match the manifest"):
        train_main(["--data", str(arrays), "--out", str(tmp_path / "run"), "--set", *TINY])


def test_a_damaged_checkpoint_is_reported(run, tmp_path):
    (tmp_path / "config.json").write_text((run / "config.json").read_text())
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit, match="cannot resume from this checkpoint"):
        train_main(["--data", str(run / "arrays"), "--out", str(tmp_path), "--set", *TINY])


def test_an_untrained_run_cannot_be_exported(run, tmp_path):
    (tmp_path / "checkpoint.pt").write_bytes((run / "checkpoint.pt").read_bytes())
    with pytest.raises(DataError, match="has no weights.pt .* train the run to the end first"):
        export(tmp_path, tmp_path / "bundle")


def test_unknown_characters_are_reported(bundle, tmp_path, capsys):
    words = tmp_path / "words.tsv"
    words.write_text("0.1\t0.5\tnaïve\n0.5\t0.9\tcafé\n")
    infer_main(
        ["--bundle", str(bundle), str(SPEECH / "bobby.wav"), "--words", str(words), "-o", str(tmp_path / "x.bvh")]
    )
    assert "characters outside the vocabulary, fed as UNK" in capsys.readouterr().err


def test_evaluate_on_speech_without_motion(bundle, tmp_path):
    """`evaluate --speech`: every recording in both modes where it has a transcript, audio only
    where it has none; clips too short for the shifted-audio baseline have no coupling gain."""
    for name in ("mary.wav", "mary.TextGrid", "bobby.wav"):
        shutil.copy(SPEECH / name, tmp_path / name)
    evaluate_main(["--bundle", str(bundle), "--speech", str(tmp_path), "--out", str(tmp_path / "speech.json")])
    result = json.loads((tmp_path / "speech.json").read_text())
    recorded = json.loads((bundle / "bundle.json").read_text())["metrics"]["real_speech"]
    assert recorded == {k: v for k, v in result.items() if k != "recordings"}, "the bundle keeps the figures"
    assert set(result["recordings"]) == {"mary.wav", "bobby.wav"}
    assert result["recordings"]["mary.wav"]["transcript"] == "mary.TextGrid"
    assert "with_transcript" in result["recordings"]["mary.wav"]
    assert "with_transcript" not in result["recordings"]["bobby.wav"]
    for mode in ("audio_only", "transcribed_audio_only", "with_transcript"):
        assert result[mode]["wrist_speed_speaking_cm_s"] >= 0.0
        assert result[mode]["coupling_gain"] is None  # both are under 10.5 s
    with pytest.raises(DataError, match="no .wav recordings"):
        evaluate_speech(bundle, tmp_path / "nothing-here")
    others = tmp_path / "others"
    others.mkdir()
    shutil.copy(SPEECH / "bobby.wav", others / "bobby.wav")
    evaluate_main(["--bundle", str(bundle), "--speech", str(others), "--record-as", "real_voices"])
    kept = json.loads((bundle / "bundle.json").read_text())["metrics"]
    assert kept["real_speech"] == recorded, "a second set of recordings is kept beside the first"
    assert kept["real_voices"]["audio_only"]["wrist_speed_speaking_cm_s"] >= 0.0
    assert kept["real_voices"] != recorded


def test_every_saved_epoch_is_scored_on_speech_as_its_own_bundle_would_be(run, bundle, tiny_corpus, tmp_path):
    """`python -m recell_train.epochs`: each epoch's figures are what `evaluate --speech` gives the
    bundle of that epoch, and against the run's own bundle the kept epoch differs by nothing."""
    speech = tmp_path / "speech"
    speech.mkdir()
    for wav in (tiny_corpus / "val" / "wav").glob("*.wav"):  # 12-16 s: long enough for a coupling gain
        shutil.copy(wav, speech / wav.name)
    out = tmp_path / "epochs.json"
    epochs_main([str(run), "--speech", str(speech), "--against", str(bundle), "--out", str(out)])
    result = json.loads(out.read_text())
    assert set(result["epochs"]) == {"1", "2"}
    for epoch, figures in result["epochs"].items():
        own = evaluate_speech(export(run, tmp_path / f"epoch-{epoch}", epoch=int(epoch)), speech)
        assert figures["audio_only"] == own["audio_only"]
        assert figures["per_recording"].keys() == own["recordings"].keys()
        assert figures["audio_only"]["coupling_gain"] is not None
    kept = result["epochs"][str(result["kept_epoch"])]["paired_gain_against"]
    assert kept["mean"] == 0.0 and kept["higher_on"] == 0 and kept["recordings"] == len(list(speech.glob("*.wav")))
    other = result["epochs"][str(3 - result["kept_epoch"])]
    differences = [
        figures["coupling_gain"] - result["against"]["per_recording"][name]["coupling_gain"]
        for name, figures in other["per_recording"].items()
    ]
    assert other["paired_gain_against"]["mean"] == pytest.approx(np.mean(differences), abs=1e-4)
    with pytest.raises(SystemExit, match="saved no such epoch .*01, 02"):
        epochs_main([str(run), "--speech", str(speech), "--epochs", "7"])
    with pytest.raises(SystemExit, match="--epochs 'x'"):
        epochs_main([str(run), "--speech", str(speech), "--epochs", "x"])


@pytest.fixture(scope="module")
def low_latency_bundle(run, tmp_path_factory) -> Path:
    """A model of 12 past frames and no future ones, with causal first-order smoothing, trained on the
    same arrays."""
    out = tmp_path_factory.mktemp("low-latency-run")
    window = ["past_frames=12", "future_frames=0", "smoothing_lookahead=0", "smoothing_order=1"]
    train_main(["--data", str(run / "arrays"), "--out", str(out), "--ae-from", str(run), "--set", *TINY, *window])
    features = add_transcript_flag(np.load(next((run / "arrays" / "val").glob("*.speech.npy"))))
    return export(out, tmp_path_factory.mktemp("bundle") / "low-latency", parity_features=features)


def test_the_window_is_a_setting_that_the_bundle_and_its_graphs_follow(low_latency_bundle, run):
    description = json.loads((low_latency_bundle / "bundle.json").read_text())
    assert description["window"] == {"past": 12, "future": 0}
    smoothing = description["smoothing"]
    assert (smoothing["window"], smoothing["order"], smoothing["lookahead"]) == (9, 1, 0)
    shapes = {s["name"]: s["shape"] for s in description["graphs"]["step"]["inputs"]}
    assert shapes["past"][1] == 13 and shapes["future_reversed"][1] == 1
    step = onnxruntime.InferenceSession(str(low_latency_bundle / "step.onnx"))
    assert [i.shape[1] for i in step.get_inputs()[:2]] == [13, 1]
    trained = Trained.load(low_latency_bundle / "weights.pt")
    assert (trained.recell.past, trained.recell.future) == (12, 0)
    features = add_transcript_flag(np.load(next((run / "arrays" / "trn").glob("*.speech.npy"))))
    result = parity(trained, low_latency_bundle, features)
    assert result["same_inputs"] < PARITY_TOLERANCE and result["free_running"] < FREE_RUNNING_TOLERANCE


def test_a_model_without_lookahead_does_not_see_the_future(low_latency_bundle, run):
    """With no future frames and causal smoothing, a change in the input at frame t moves no latent
    and no pose before t."""
    trained = Trained.load(low_latency_bundle / "weights.pt")
    features = add_transcript_flag(np.load(next((run / "arrays" / "trn").glob("*.speech.npy"))))[:80]
    changed = features.copy()
    changed[50:] += 1.0
    before, after = generate(trained, features), generate(trained, changed)
    assert np.array_equal(before.latents[:50], after.latents[:50])
    assert not np.allclose(before.latents[50:], after.latents[50:])
    assert np.array_equal(before.poses[:50], after.poses[:50])
    assert not np.allclose(before.poses[50:], after.poses[50:])


def test_recell_serves_a_low_latency_bundle_as_pytorch_computes_it(low_latency_bundle, tmp_path):
    golden = tmp_path / "golden"
    infer_main(
        [
            "--bundle",
            str(low_latency_bundle),
            str(SPEECH / "bobby.wav"),
            "-o",
            str(tmp_path / "b.bvh"),
            "--golden",
            str(golden),
        ]
    )
    expected = np.load(golden / "poses.npy")
    out = tmp_path / "bobby.jsonl"
    recell.run("generate", SPEECH / "bobby.wav", "--bundle", low_latency_bundle, "--rotation", "rotvec", "-o", out)
    poses = [json.loads(line) for line in out.read_text().splitlines()]
    served = np.array([p["root"] + [v for r in p["rotations"] for v in r] for p in poses])
    assert served.shape == expected.shape
    assert np.abs(served - expected).max() < 1e-3


def test_a_negative_window_is_refused(run, tmp_path):
    with pytest.raises(SystemExit, match="future_frames = -1: a window's frames are 0 or more"):
        train_main(["--data", str(run / "arrays"), "--out", str(tmp_path), "--set", "future_frames=-1"])
    with pytest.raises(SystemExit, match="smoothing_lookahead = 9: the 9-frame filter reads 0 to 8 ahead"):
        train_main(["--data", str(run / "arrays"), "--out", str(tmp_path), "--set", "smoothing_lookahead=9"])
    with pytest.raises(SystemExit, match="smoothing_window = 8, smoothing_order = 3: the window is odd, above"):
        train_main(["--data", str(run / "arrays"), "--out", str(tmp_path), "--set", "smoothing_window=8"])
    with pytest.raises(SystemExit, match="not a valid int for past_frames"):
        train_main(["--data", str(run / "arrays"), "--out", str(tmp_path), "--set", "past_frames=many"])
    with pytest.raises(SystemExit, match="not a valid bool for normalise_level"):
        train_main(["--data", str(run / "arrays"), "--out", str(tmp_path), "--set", "normalise_level=yes"])


def test_a_timbre_blind_bundle_reads_the_level_and_the_transcript_but_not_the_timbre(run, tmp_path):
    """With `timbre_blind`, MFCC 1.. reach nothing: the exported frame encoder gives the same
    encodings whatever they are, while the level (c0) and the text still count; the graphs equal
    PyTorch as for any bundle."""
    out = tmp_path / "run"
    train_main(
        ["--data", str(run / "arrays"), "--out", str(out), "--ae-from", str(run), "--set", *TINY, "timbre_blind=true"]
    )
    features = add_transcript_flag(np.load(next((run / "arrays" / "val").glob("*.speech.npy"))))
    bundle = export(out, tmp_path / "blind", parity_features=features)
    trained = Trained.load(bundle / "weights.pt")
    assert trained.recell.encoder.reads is not None
    result = parity(trained, bundle, features)
    assert result["same_inputs"] < PARITY_TOLERANCE and result["free_running"] < FREE_RUNNING_TOLERANCE
    encoder = onnxruntime.InferenceSession(str(bundle / "frame_encoder.onnx"))
    frames = features[:40].astype(np.float32)
    columns = data_module.load(run / "arrays").mfcc_columns

    def encode(x):
        return encoder.run(None, {encoder.get_inputs()[0].name: x})[0]

    recoloured, louder, worded = frames.copy(), frames.copy(), frames.copy()
    recoloured[:, 1:columns] += np.random.default_rng(0).standard_normal((40, columns - 1)).astype(np.float32)
    louder[:, 0] += 3.0
    worded[:, columns] = 1.0 - worded[:, columns]
    assert np.array_equal(encode(recoloured), encode(frames))
    assert not np.allclose(encode(louder), encode(frames))
    assert not np.allclose(encode(worded), encode(frames))
    assert "reads only c0" in reading_line(trained.weights["config"])
    assert reading_line(Trained.load(run / "weights.pt").weights["config"]) == ""
