import pytest

from cdp_sim.seeds import DEVELOPMENT, RANGES, TEST, TRAINING, seed_range


def test_the_seed_ranges_are_disjoint_and_cover_every_seed_once():
    seen = set()
    for seeds in RANGES.values():
        assert not seen & {seeds.start, seeds.stop - 1}
        seen |= {seeds.start, seeds.stop - 1}
    assert TRAINING.stop == DEVELOPMENT.start and DEVELOPMENT.stop == TEST.start
    assert [seed_range(s) for s in (0, 499_999, 500_000, 899_999, 900_000, 999_999)] == [
        "training", "training", "development", "development", "test", "test"]


def test_a_seed_outside_every_range_is_refused():
    with pytest.raises(ValueError, match="outside every range"):
        seed_range(TEST.stop)
