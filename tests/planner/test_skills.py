"""Every atomic skill's step budget is one stated multiple of its scripted expert's median
demonstration length, as measured and committed."""

import json
from pathlib import Path

from cbfocus.planner.skills import BUDGET_MULTIPLE, EXPERT_MEDIAN_STEPS, SKILLS, budget_from_length
from cbfocus.sim.registry import TRAINING

MEASURED = Path(__file__).resolve().parents[2] / "bench" / "results" / "expert_lengths.json"


def test_budgets_are_one_multiple_of_the_experts_median():
    assert set(EXPERT_MEDIAN_STEPS) == set(SKILLS) == set(TRAINING)
    for name, skill in SKILLS.items():
        median = EXPERT_MEDIAN_STEPS[name]
        assert skill.step_budget == budget_from_length(median) >= BUDGET_MULTIPLE * median
        assert skill.step_budget - BUDGET_MULTIPLE * median < 10     # rounded up to 10 steps, no more


def test_the_medians_are_the_measured_ones():
    """``python -m cbfocus.sim lengths --out bench/results/expert_lengths.json`` wrote them from the
    data set's demonstrations; a budget differs from no measured median."""
    rows = json.loads(MEASURED.read_text())
    assert {k: r["median"] for k, r in rows.items()} == EXPERT_MEDIAN_STEPS
    for name, r in rows.items():
        assert r["demonstrations"] == 100 and r["budget"] == SKILLS[name].step_budget
        assert r["p95"] < SKILLS[name].step_budget   # the expert's slow episodes fit with room to spare


def test_budget_from_length():
    assert budget_from_length(155.0) == 310 and budget_from_length(163.5) == 330 and budget_from_length(311.5) == 630
