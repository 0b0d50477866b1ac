"""evaluation.spread: mean and range over seeds, and the win rule, on hand-made numbers."""
import pytest

from posebert_jax.evaluation.spread import format_cell, gather, spread_table, summarise, verdict


def test_summary_is_mean_range_and_population_std():
    s = summarise([21.4, 21.9, 21.1])
    assert s["mean"] == pytest.approx(21.466666, abs=1e-6)
    assert (s["min"], s["max"]) == (21.1, 21.9) and s["spread"] == pytest.approx(0.8)
    assert s["std"] == pytest.approx(((0.066666 ** 2 + 0.433333 ** 2 + 0.366666 ** 2) / 3) ** 0.5,
                                     abs=1e-5)
    assert s["n"] == 3 and s["missing"] == 0


def test_missing_and_non_finite_values_are_left_out_and_counted():
    s = summarise([20.0, None, float("nan"), 22.0])
    assert (s["n"], s["missing"], s["mean"], s["spread"]) == (2, 2, 21.0, 2.0)
    empty = summarise([None, None])
    assert empty["mean"] is None and empty["n"] == 0
    assert format_cell(empty) == "n/m"


def test_a_margin_beyond_the_spread_is_a_win():
    v = verdict({"posebert": [21.0, 21.5, 22.0], "savgol": [24.9] * 3, "input": [48.6] * 3})
    assert (v["best"], v["runner_up"], v["win"]) == ("posebert", "savgol", True)
    assert v["margin"] == pytest.approx(3.4) and v["spread"] == pytest.approx(1.0)
    assert v["text"].startswith("posebert by 3.40 > spread 1.00")


def test_a_margin_within_the_spread_is_not_a_win():
    # PoseBERT's mean is best by 0.07 mm, but its seeds spread over 1.5 mm
    v = verdict({"posebert": [24.0, 25.5, 25.0], "savgol": [24.9, 24.9, 24.9]})
    assert v["best"] == "posebert" and not v["win"]
    assert v["text"].startswith("within spread")
    # the larger of the two spreads counts, and a margin equal to it is no win
    assert not verdict({"a": [1.0, 2.0], "b": [2.0, 2.2]})["win"]            # 0.6 <= max(1.0, 0.2)
    assert verdict({"a": [1.0, 2.0], "b": [3.5, 2.5]})["win"]                # 1.5 > max(1.0, 1.0)
    assert not verdict({"a": [10.0, 10.0], "b": [11.0, 13.0]})["win"]        # 2.0 <= 2.0
    assert verdict({"a": [10.0, 10.0], "b": [12.5, 13.0]})["win"]            # 2.75 > 0.5


def test_higher_is_better_and_degenerate_rows():
    v = verdict({"pck_a": [0.90, 0.92], "pck_b": [0.80, 0.81]}, lower_is_better=False)
    assert v["best"] == "pck_a" and v["win"]
    assert verdict({"a": [None]})["text"] == "n/m"
    assert not verdict({"a": [1.0, 2.0]})["win"]                             # nothing to compare


def test_table_cells_and_verdicts():
    rows = {"denoise": {"savgol": [24.9] * 3, "posebert": [21.0, 21.5, 22.0]},
            "fill": {"savgol": [12.4] * 3, "posebert": [11.9, 12.6, 13.1]}}
    md = spread_table(rows, ("savgol", "posebert"), names={"posebert": "PoseBERT"})
    head, _, den, fil = md.splitlines()
    assert head == "| row | savgol | PoseBERT | verdict |"
    assert den == "| denoise | 24.9 | 21.5 (21.0-22.0) | PoseBERT by 3.40 > spread 1.00 |"
    assert fil.startswith("| fill | 12.4 | 12.5 (11.9-13.1) | within spread")


def test_gather_reads_paths_of_every_seed():
    seeds = [{"drop_curve": [{"rate": 0.0, "posebert": 20.0}, {"rate": 0.5, "posebert": 30.0}]},
             {"drop_curve": [{"rate": 0.0, "posebert": 21.0}]}]
    rows = gather(seeds, {"drop 50%": {"posebert": ("drop_curve", 1, "posebert")},
                          "drop 0%": {"posebert": ("drop_curve", 0, "posebert")}})
    assert rows == {"drop 50%": {"posebert": [30.0, None]}, "drop 0%": {"posebert": [20.0, 21.0]}}


def test_the_focus_column_judges_a_model_against_the_best_baseline_only():
    rows = {"future h=5": {"no_velocity": [100.0] * 2, "velocity": [90.0] * 2,
                           "posebert": [81.0, 82.0], "bigru": [81.2, 83.0]}}
    md = spread_table(rows, ("no_velocity", "velocity", "posebert", "bigru"), focus="posebert",
                      against=("no_velocity", "velocity"))
    head, _, line = md.splitlines()
    assert head.endswith("| verdict | posebert vs the best baseline |")
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[-2].startswith("within spread (posebert vs bigru")    # 0.6 <= 1.8
    assert cells[-1] == "posebert by 8.50 > spread 1.00"                # vs velocity, not bi-GRU
