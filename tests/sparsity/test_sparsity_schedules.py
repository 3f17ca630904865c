import pytest

from sparsekit.sparsity import (
    ExplicitSchedule,
    GeometricSchedule,
    KeepSchedule,
    QuadraticSchedule,
    Warmup,
    mean_keep_ratio,
)
from sparsekit.sparsity.schedules import keep_count, layer_fractions, quadratic_lkr


@pytest.mark.parametrize(
    ("tkr", "expected"),
    [
        # LKR_l = TKR + (1 - TKR)(1 - l/12)^2 at l = 3, 6, 9, 12
        (0.5, [0.5 + 0.5 * 0.5625, 0.5 + 0.5 * 0.25, 0.5 + 0.5 * 0.0625, 0.5]),
        (0.3, [0.3 + 0.7 * 0.5625, 0.3 + 0.7 * 0.25, 0.3 + 0.7 * 0.0625, 0.3]),
        (0.1, [0.1 + 0.9 * 0.5625, 0.1 + 0.9 * 0.25, 0.1 + 0.9 * 0.0625, 0.1]),
    ],
)
def test_quadratic_lkr_at_twelve_layers(tkr, expected):
    got = [quadratic_lkr(tkr, layer, 12) for layer in (3, 6, 9, 12)]
    assert got == pytest.approx(expected, abs=1e-12)


def test_quadratic_lkr_matches_the_papers_first_site_values():
    # supplement table: LKR_6 = 0.63 / 0.48 / 0.33 for TKR 0.5 / 0.3 / 0.1 at L = 12
    got = [quadratic_lkr(t, 6, 12) for t in (0.5, 0.3, 0.1)]
    assert got == pytest.approx([0.63, 0.48, 0.33], abs=0.0051)


def test_quadratic_schedule_maps_0_based_sites_to_1_based_layers():
    s = QuadraticSchedule(0.5, 12, (5, 7))
    assert s.ratios() == {5: quadratic_lkr(0.5, 6, 12), 7: quadratic_lkr(0.5, 8, 12)}


def test_geometric_schedule_is_rho_to_the_k():
    assert GeometricSchedule(0.7, (3, 6, 9)).ratios() == pytest.approx({3: 0.7, 6: 0.49, 9: 0.343})


def test_mean_keep_ratio_of_a_hand_computed_schedule():
    # 12 layers; sites before 0-based 5, 7, 9 at 0.63, 0.53, 0.50; reactivate before 11:
    # layers 0-4 dense (5), 5-6 at 0.63, 7-8 at 0.53, 9-10 at 0.50, 11 dense
    ratios = {5: 0.63, 7: 0.53, 9: 0.50}
    expected = (5 * 1.0 + 2 * 0.63 + 2 * 0.53 + 2 * 0.50 + 1.0) / 12
    assert mean_keep_ratio(ratios, 12, reactivate_at=11) == pytest.approx(expected)
    assert layer_fractions(ratios, 12, reactivate_at=11)[-1] == 1.0


def test_mean_keep_ratio_with_restore_every_block_counts_only_site_layers():
    ratios = {l: 0.5 for l in range(6, 12)}
    assert mean_keep_ratio(ratios, 12, restore_each_block=True) == pytest.approx(0.75)


def test_linear_warmup_moves_from_dense_to_target():
    ks = KeepSchedule(ExplicitSchedule({2: 0.2}), Warmup("linear", 100))
    assert ks.keep_ratio_at(2, 0) == 1.0
    assert ks.keep_ratio_at(2, 50) == pytest.approx(0.6)
    assert ks.keep_ratio_at(2, 100) == pytest.approx(0.2)
    assert ks.keep_ratio_at(2, 10**6) == pytest.approx(0.2)
    assert ks.keep_ratio_at(2, None) == pytest.approx(0.2)
    assert ks.keep_ratio_at(3, 50) is None


def test_flat_warmup_applies_the_target_from_the_start():
    ks = KeepSchedule(ExplicitSchedule({0: 0.3}), Warmup("flat", 100))
    assert ks.keep_ratio_at(0, 0) == pytest.approx(0.3)


def test_keep_count_floors_without_float_error():
    assert keep_count(0.3, 10) == 3
    assert keep_count(0.5, 7) == 3
    assert keep_count(0.001, 10) == 1
    assert keep_count(1.0, 10) == 10
