"""The simulated caliper season: deterministic, valid input, and the growth model finds its slow fruit."""

import pytest

from smallcrop_pipelines.growth.calipers import read_caliper_csv
from smallcrop_pipelines.growth.model import fruitlet_growth
from smallcrop_pipelines.sim.calipers import simulate_caliper_season


def test_deterministic_per_seed(tmp_path):
    simulate_caliper_season(tmp_path / "a.csv", seed=3)
    simulate_caliper_season(tmp_path / "b.csv", seed=3)
    simulate_caliper_season(tmp_path / "c.csv", seed=4)
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    assert (tmp_path / "a.csv").read_bytes() != (tmp_path / "c.csv").read_bytes()


@pytest.mark.parametrize("seed", range(5))
def test_growth_model_flags_the_slow_growers(tmp_path, seed):
    truth = simulate_caliper_season(tmp_path / "cal.csv", seed=seed, n_tags=10)
    readings = read_caliper_csv(tmp_path / "cal.csv")  # the simulator writes valid contract input
    growth = fruitlet_growth(readings, "caliper")
    season = growth[(growth.start_day == growth.start_day.min()) & (growth.end_day == growth.end_day.max())]
    season = season[season.growth_mm.notna()]  # measured on both days (dropped fruit are missing)
    flagged = set(season.loc[season.predicted_abscise.fillna(False).astype(bool), "track_id"])
    slow = {f"{t['tag_id']}/{t['fruit']}" for t in truth if t["slow"]} & set(season.track_id)
    assert flagged, "no fruit predicted to abscise"
    # over the whole season slow growers (~0.06 mm/day) grow far less than half of the fastest
    # (~0.35 mm/day plus spread): the 50 %-of-MFG rule must flag every one of them; it also
    # flags the slowest of the normal growers (Greene's rule over-predicts), so check the order
    outliers = set(season.loc[season.outlier.fillna(False).astype(bool), "track_id"])  # |Z| > 3: left out
    assert slow <= flagged | outliers
    rate = {f"{t['tag_id']}/{t['fruit']}": t["rate_mm_per_day"] for t in truth}
    kept = set(season.track_id) - outliers
    assert max(rate[t] for t in flagged) < min(rate[t] for t in kept - flagged) + 0.05
