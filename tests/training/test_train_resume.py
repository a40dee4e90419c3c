"""train -> checkpoint -> resume continues exactly like an uninterrupted run."""
import csv

import pytest
import torch

from sgetaichi.training import Trainer
from sgetaichi.training import checkpoint as ck

import training_double as d

CFG = dict(batch_size=2, single={"epochs": 2}, multi={"epochs": 1, "clip_len": 2}, checkpoint_interval=4,
           keep_checkpoints=0, ema={"enabled": True, "decay": 0.9})


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    cfg = d.base_config(**CFG)
    t = Trainer(cfg, tmp_path_factory.mktemp("full"), d.COMPONENTS)
    history = t.run()
    return cfg, [h["loss"] for h in history], t


@pytest.mark.parametrize("killed_after, resumed_from", [(9, 8), (13, 12)])
def test_resume_gives_the_same_next_losses(uninterrupted, tmp_path, killed_after, resumed_from):
    cfg, full, ref = uninterrupted
    assert len(full) == 12 + 4          # 2 epochs x 6 batches of single frames, 9 clips // 2
    assert len(set(full)) == len(full)  # the losses move: equality below is not trivial
    first = Trainer(cfg, tmp_path, d.COMPONENTS).run(stop_after=killed_after)
    assert [h["loss"] for h in first] == full[:killed_after]
    assert ck.latest_checkpoint(tmp_path).name == ck.checkpoint_name(resumed_from)
    # Scramble the global RNG streams: resume must restore them, not rely on them.
    torch.manual_seed(12345)
    resumed = Trainer(cfg, tmp_path, d.COMPONENTS, resume=True)
    rest = [h["loss"] for h in resumed.run()]
    assert rest == full[resumed_from:]
    for (name, a), b in zip(ref.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(a, b), name
    for a, b in zip(ref.ema.module.state_dict().values(), resumed.ema.module.state_dict().values()):
        assert torch.equal(a, b)
    with open(tmp_path / "log.csv") as f:
        steps = [int(r["global_step"]) for r in csv.DictReader(f)]
    assert steps == list(range(1, len(full) + 1))   # no duplicated rows after the resume


def test_resume_without_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(ck.CheckpointError, match="no checkpoint in"):
        Trainer(d.base_config(), tmp_path, d.COMPONENTS, resume=True)


def test_finished_run_resumes_to_nothing(uninterrupted, tmp_path):
    cfg, full, _ = uninterrupted
    Trainer(cfg, tmp_path, d.COMPONENTS).run()
    assert Trainer(cfg, tmp_path, d.COMPONENTS, resume=True).run() == []
    assert (tmp_path / "model_final.pth").is_file()


def test_resume_with_another_model_names_the_checkpoint(uninterrupted, tmp_path):
    cfg, _, _ = uninterrupted
    Trainer(cfg, tmp_path, d.COMPONENTS).run(stop_after=4)
    other = {**cfg, "model": {**cfg["model"], "hidden": cfg["model"]["hidden"] + 1}}
    with pytest.raises(ck.CheckpointError, match="iter_0000004.pth does not fit the model"):
        Trainer(other, tmp_path, d.COMPONENTS, resume=True)


def damage(path, how):
    if how == "truncate":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    else:   # flip bytes inside a weight: torch.load still succeeds, the hash does not
        w = ck.load_checkpoint(path)["model"]["head.weight"]
        raw = bytearray(path.read_bytes())
        at = raw.find(w.numpy().tobytes())
        assert at > 0
        raw[at + 8: at + 16] = bytes(8)
        path.write_bytes(bytes(raw))


@pytest.mark.parametrize("how", ["truncate", "flip"])
def test_resume_falls_back_to_the_newest_intact_checkpoint(uninterrupted, tmp_path, capsys, how):
    cfg, full, ref = uninterrupted
    Trainer(cfg, tmp_path, d.COMPONENTS).run(stop_after=9)
    cdir = ck.checkpoint_dir(tmp_path)
    damage(cdir / ck.checkpoint_name(8), how)
    stale = cdir / ".iter_0000012.pth.tmp-4242"
    stale.write_bytes(b"half a checkpoint")
    capsys.readouterr()
    resumed = Trainer(cfg, tmp_path, d.COMPONENTS, resume=True)
    out = capsys.readouterr().out
    assert resumed.resumed_from.name == ck.checkpoint_name(4)
    assert "skipping iter_0000008.pth" in out and "falling back" in out and ".iter_0000012.pth.tmp-4242" in out
    assert not stale.exists()
    assert [h["loss"] for h in resumed.run()] == full[4:]
    for (name, a), b in zip(ref.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(a, b), name


def test_resume_from_a_named_checkpoint_file(uninterrupted, tmp_path):
    cfg, full, _ = uninterrupted
    Trainer(cfg, tmp_path, d.COMPONENTS).run(stop_after=9)
    path = ck.checkpoint_dir(tmp_path) / ck.checkpoint_name(4)
    resumed = Trainer(cfg, tmp_path, d.COMPONENTS, resume=path)
    assert resumed.resumed_from == path
    assert [h["loss"] for h in resumed.run()] == full[4:]
    with pytest.raises(ck.CheckpointError, match="is a directory"):
        Trainer(cfg, tmp_path, d.COMPONENTS, resume=tmp_path)
    damage(path, "flip")
    with pytest.raises(ck.CheckpointError, match="iter_0000004.pth fails its content hash"):
        Trainer(cfg, tmp_path, d.COMPONENTS, resume=path)   # a named file has no fallback
    with pytest.raises(ck.CheckpointError, match="holds weights only"):
        Trainer(cfg, tmp_path, d.COMPONENTS, resume=tmp_path / "model_final.pth")


# A clip stage with warm-up and whole-clip augmentation: 6 single steps, then 2 epochs of
# 3 batches of clips (1 warm-up + 2 supervised frames, 2 clips per scene).
CLIP_CFG = dict(batch_size=2, single={"epochs": 1},
                multi={"epochs": 2, "clip_len": 2, "warmup_frames": 1,
                       "augment": {"flip_prob": 0.5, "max_rotation_deg": 5.0}},
                checkpoint_interval=2, keep_checkpoints=0)


@pytest.mark.parametrize("killed_after, resumed_from", [(9, 8), (11, 10)])
def test_resume_in_the_middle_of_a_warmup_clip_stage(tmp_path, killed_after, resumed_from):
    cfg = d.base_config(**CLIP_CFG)
    ref = Trainer(cfg, tmp_path / "full", d.COMPONENTS)
    calls = {"n": 0}
    real = ref.model.warmup
    ref.model.warmup = lambda f, s: (calls.__setitem__("n", calls["n"] + 1), real(f, s))[1]
    full = [h["loss"] for h in ref.run()]
    assert len(full) == 6 + 6 and calls["n"] == 6 and len(set(full)) == len(full)
    work = tmp_path / "killed"
    Trainer(cfg, work, d.COMPONENTS).run(stop_after=killed_after)
    assert ck.latest_checkpoint(work).name == ck.checkpoint_name(resumed_from)
    torch.manual_seed(999)
    resumed = Trainer(cfg, work, d.COMPONENTS, resume=True)
    assert resumed.position["stage_index"] == 1 and resumed.position["iteration"] == resumed_from - 6
    assert [h["loss"] for h in resumed.run()] == full[resumed_from:]
    for (name, a), b in zip(ref.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(a, b), name
