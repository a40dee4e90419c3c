"""sgetaichi.seeding: the one seed formula, and the streams that use it draw what they drew before."""
import torch

from sgetaichi import seeding


def test_the_formula_and_its_nesting():
    assert seeding.stream_seed(3, 5) == 3 * 1_000_003 + 5
    assert seeding.stream_seed(seeding.stream_seed(2, 1, 7919), 4) == (2 * 7919 + 1) * 1_000_003 + 4
    a = torch.rand(3, generator=seeding.generator(7, 2))
    assert torch.equal(a, torch.rand(3, generator=torch.Generator().manual_seed(7 * 1_000_003 + 2)))


def test_the_training_streams_keep_their_draws():
    """The helper replaced inline formulas: the same seeds, so the same epochs, flips and rescales."""
    from sgetaichi.training.augment import SceneAugment
    from sgetaichi.training.image_pretrain import _order
    from sgetaichi.training.image_rescale import ImageRescale
    from sgetaichi.training.sampler import epoch_order

    assert epoch_order(10, 4, 2) == torch.randperm(10, generator=torch.Generator().manual_seed(4 * 1_000_003 + 2)).tolist()
    perm = torch.randperm(6, generator=torch.Generator().manual_seed(3 * 100_003 + 1))
    assert _order(6, 2, 3, 3) == [int(perm[k]) for k in range(0, 3)]     # iteration 2: samples 6-8 = pass 1
    aug = SceneAugment.__new__(SceneAugment)
    aug.seed, aug.epoch, aug.flip_prob, aug.max_rotation = 5, 2, 0.5, 0.3
    u = torch.rand(2, generator=torch.Generator().manual_seed((5 * 7919 + 2) * 1_000_003 + 9), dtype=torch.float64)
    assert aug.draw(9) == (bool(u[0] < 0.5), float((2 * u[1] - 1) * 0.3))
    rs = ImageRescale.__new__(ImageRescale)
    rs.seed, rs.epoch, rs.lo, rs.hi = 5, 2, 0.4, 0.6
    u = float(torch.rand(1, generator=torch.Generator().manual_seed((5 * 6007 + 2) * 1_000_033 + 9 + 17),
                         dtype=torch.float64))
    assert rs.draw(9) == 0.4 + 0.2 * u
