"""tools/pretrain_image.py's logic: the image part trained alone, written, loaded, resumed; bad files."""
import csv
from dataclasses import dataclass

import pytest
import torch

from sgetaichi.data.dataset import collate
from sgetaichi.models import DEFAULTS, build_model, merge
from sgetaichi.models.image_pretrained import FROZEN_IMAGE_PARTS, IMAGE_PARTS, image_part_state, load_image_part
from sgetaichi.training.image_pretrain import image_losses, pretrain_image

from synthetic import TABLE, SceneFrames, tiny_cfg

MODEL = tiny_cfg(loss={"image_semantic_weight": 1.0, "thing_weight": 5.0, "depth_thing_weight": 5.0})


def _build_dataset(root, format, split="train", clip_len=None):
    assert split == "train" and clip_len is None   # only the training split, as single frames
    return SceneFrames()


@dataclass
class _Comp:
    build_model = staticmethod(build_model)
    build_dataset = staticmethod(_build_dataset)
    collate = staticmethod(collate)


CFG = {"data": {"format": "nuscenes", "root": "unused", "split": None, "train": {}, "val": {}},
       "model": merge(DEFAULTS, MODEL), "train": {"optimizer": {"weight_decay": 0.01}}}


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_pretraining_fits_the_image_losses_and_writes_a_file_the_model_loads(tmp_path):
    out = tmp_path / "img.pth"
    summary = pretrain_image(CFG, _Comp(), out, iters=12, batch_size=1, lr=5e-3, seed=1)
    rows = _rows(str(out) + ".log.csv")
    assert len(rows) == 12 and summary["iters"] == 12
    first = sum(float(r["loss"]) for r in rows[:2])
    last = sum(float(r["loss"]) for r in rows[-2:])
    assert last < first   # two frames, seen six times each: the losses fall
    state = torch.load(out, weights_only=True)
    assert state and all(k.startswith(IMAGE_PARTS) for k in state)
    assert any(k.startswith("lifting.head.") for k in state) and any(k.startswith("image_sem_head.") for k in state)
    torch.manual_seed(123)
    fresh = build_model(MODEL, TABLE)
    loaded = build_model({**MODEL, "image_pretrained": str(out)}, TABLE)
    for k, v in state.items():
        assert torch.equal(loaded.state_dict()[k], v), k
    assert not all(torch.equal(fresh.state_dict()[k], v) for k, v in state.items())
    assert not (tmp_path / "img.pth.state.pth").exists()   # finished: no resumable state left behind


def test_the_losses_train_the_image_part_only():
    model = build_model(MODEL, TABLE).train()
    batch = collate([SceneFrames()[0]])
    losses = image_losses(model, batch)
    assert set(losses) == {"depth", "image_sem", "loss"} and all(bool(torch.isfinite(v)) for v in losses.values())
    losses["loss"].backward()
    for k, p in model.named_parameters():
        if k.startswith(("backbone.", "lifting.head.depth", "lifting.head.trunk", "image_sem_head.")):
            assert p.grad is not None and float(p.grad.abs().sum()) > 0, k
        elif not k.startswith(IMAGE_PARTS):
            assert p.grad is None, k
    with pytest.raises(ValueError, match="image_semantic_weight"):
        image_losses(build_model(tiny_cfg(), TABLE), batch)
    with pytest.raises(KeyError, match="lidar_depth"):
        image_losses(model, {k: v for k, v in batch.items() if k != "lidar_depth"})


def test_a_killed_pretraining_resumes_to_the_same_weights(tmp_path):
    torch.use_deterministic_algorithms(True)
    try:
        whole = pretrain_image(CFG, _Comp(), tmp_path / "a.pth", iters=4, batch_size=1, seed=2)

        def die(it, total, vals):
            if it == 3:
                raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            pretrain_image(CFG, _Comp(), tmp_path / "b.pth", iters=4, batch_size=1, seed=2, save_every=2,
                           progress=die)
        assert (tmp_path / "b.pth.state.pth").exists() and not (tmp_path / "b.pth").exists()
        pretrain_image(CFG, _Comp(), tmp_path / "b.pth", iters=4, batch_size=1, seed=2, save_every=2, resume=True)
    finally:
        torch.use_deterministic_algorithms(False)
    a, b = torch.load(tmp_path / "a.pth", weights_only=True), torch.load(tmp_path / "b.pth", weights_only=True)
    assert whole["iters"] == 4 and set(a) == set(b)
    for k in a:
        assert torch.allclose(a[k].double(), b[k].double(), atol=1e-6), k
    assert [r["iter"] for r in _rows(tmp_path / "b.pth.log.csv")] == ["1", "2", "3", "3", "4"]


def test_bad_image_part_files_are_named(tmp_path):
    model = build_model(MODEL, TABLE)
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        load_image_part(model, tmp_path / "nope.pth")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pth could not be read"):
        load_image_part(model, junk)
    state = image_part_state(model)
    extra = tmp_path / "extra.pth"
    torch.save({**state, "decoder.foo": torch.zeros(1)}, extra)
    with pytest.raises(ValueError, match=r"unexpected keys \['decoder.foo'\]"):
        load_image_part(model, extra)
    short = tmp_path / "short.pth"
    torch.save({k: v for k, v in state.items() if not k.startswith("image_sem_head.")}, short)
    with pytest.raises(ValueError, match="missing keys.*image_sem_head.weight"):
        load_image_part(model, short)
    full = tmp_path / "full.pth"
    torch.save(state, full)
    narrow = {**tiny_cfg(loss={"image_semantic_weight": 1.0}, neck={"channels": 8}), "image_pretrained": str(full)}
    with pytest.raises(ValueError, match="full.pth does not fit.*shape mismatches"):
        build_model(narrow, TABLE)


def test_image_part_readouts_score_every_labelled_cell():
    from sgetaichi.training.readouts import image_part_confusions

    model = build_model(MODEL, TABLE)
    conf = image_part_confusions(model, SceneFrames(), collate, torch.device("cpu"))
    n = model.labels.num_nonfree
    assert conf["depth"].shape == (n, 3) and conf["image"].shape == (n, n)
    assert conf["image"].sum() >= conf["depth"][:, 0].sum() > 0   # depth also needs the return in range
    with pytest.raises(ValueError, match="2D class head"):
        image_part_confusions(build_model(tiny_cfg(), TABLE), SceneFrames(), collate, torch.device("cpu"))


def test_a_checkpoint_is_evaluated_without_the_files_it_was_initialised_from(tmp_path):
    from sgetaichi.training.weights import for_checkpoint

    cfg = {**MODEL, "image_pretrained": str(tmp_path / "gone.pth"), "backbone": {**MODEL["backbone"],
                                                                                 "pretrained": "gone_too.pth"}}
    with pytest.raises(FileNotFoundError, match="gone.pth"):
        build_model({**cfg, "backbone": MODEL["backbone"]}, TABLE)
    off = for_checkpoint(cfg)
    assert off["image_pretrained"] is None and off["backbone"]["pretrained"] is None
    assert cfg["image_pretrained"].endswith("gone.pth")   # the config itself is left alone
    build_model(off, TABLE)
    assert for_checkpoint({"hidden": 4}) == {"hidden": 4}   # a model double's config passes through


def test_a_frozen_image_part_keeps_its_weights_and_statistics_while_the_rest_trains():
    torch.manual_seed(0)
    model = build_model({**MODEL, "freeze_image": True}, TABLE).train()
    frozen = {k: v.clone() for k, v in model.state_dict().items() if k.startswith(FROZEN_IMAGE_PARTS)}
    assert any(".running_mean" in k for k in frozen)   # BatchNorm statistics are among them
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    batch = collate([SceneFrames()[0]])
    for _ in range(2):
        out, state = model(batch)
        losses, _ = model.losses(out, batch, state)
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
    for k, v in model.state_dict().items():
        if k in frozen:
            assert torch.equal(v, frozen[k]), k
    names = {k for k, _ in model.named_parameters()}
    assert all(not p.requires_grad for k, p in model.named_parameters() if k.startswith(FROZEN_IMAGE_PARTS))
    ctx = model.lifting.head.context.weight   # the projection the pre-training leaves untrained still learns
    assert ctx.requires_grad and ctx.grad is not None and float(ctx.grad.abs().sum()) > 0
    assert "loss_image_sem" not in losses and "loss_depth" in losses   # depth is still logged
    assert {k for k in names if k.startswith(IMAGE_PARTS) and not k.startswith(FROZEN_IMAGE_PARTS)} == {
        "lifting.head.context.weight", "lifting.head.context.bias"}
    # a model that trains its image part is unchanged by the key's default
    assert all(p.requires_grad for p in build_model(MODEL, TABLE).parameters())
    with pytest.raises(ValueError, match="freeze_image.*image_semantic_weight"):
        build_model({**tiny_cfg(), "freeze_image": True}, TABLE)


def test_train_mode_keeps_the_frozen_batchnorm_layers_in_eval_mode():
    def bn(model, prefix):
        return [m for n, m in model.named_modules() if n.startswith(prefix) and isinstance(m, torch.nn.BatchNorm2d)]

    frozen_bn = build_model({**MODEL, "backbone": {**MODEL["backbone"], "frozen_bn": True}}, TABLE).train()
    assert bn(frozen_bn, "backbone.") and not any(m.training for m in bn(frozen_bn, "backbone."))
    assert all(m.training for m in bn(frozen_bn, "lifting."))   # only the backbone's
    both = build_model({**MODEL, "freeze_image": True, "backbone": {**MODEL["backbone"], "frozen_bn": True}},
                       TABLE).train()
    assert not any(m.training for m in bn(both, "backbone.") + bn(both, "lifting.head.trunk."))
    assert all(m.training for m in bn(build_model(MODEL, TABLE).train(), ""))
