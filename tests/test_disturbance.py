"""Tests of sim.disturbance: the push test after the lift (firm grasps pass, weak ones fail), run on a
copy of the state so that the trial goes on undisturbed, and seeded like the rest of the trial."""

from __future__ import annotations

import json
import math

import pytest

from benchmarks.bench_trial import SCRIPTED, scene_for
from sim.disturbance import DIRECTIONS
from sim.executor import TrialSettings, run_trial

pytestmark = pytest.mark.menagerie

BOX_TOP = {g.name: g for g in SCRIPTED}["box_top"].pose


@pytest.fixture(scope="module")
def box_scene():
    return scene_for("box")


@pytest.fixture(scope="module")
def firm(box_scene):
    return run_trial(None, None, BOX_TOP, "lift", 0, scene=box_scene)


def test_firm_grasp_passes_every_push(firm):
    d = firm.disturbance
    assert firm.lifted and d is not None and d.error is None
    assert d.passed
    assert len(d.shift_mm) == len(d.turn_deg) == len(DIRECTIONS)
    assert max(d.shift_mm) < 20.0 and max(d.turn_deg) < 15.0  # the stated tolerances
    # it survived its push in every direction, so the ramp started there and went further
    assert min(d.survived_ratio) >= d.force_ratio
    assert d.max_force_ratio == pytest.approx(min(d.survived_ratio))


def test_push_beyond_what_the_pads_can_hold_fails(box_scene, firm):
    # The same grasp under a push of 200 weights (the 2F-85's ~20 N pads on a 100 g box): it must fail,
    # and the largest force it survived is the firm test's figure, below the push.
    strong = TrialSettings(disturb_ratio=200.0, disturb_ramp_max=200.0)
    r = run_trial(None, None, BOX_TOP, "lift", 0, scene=box_scene, settings=strong)
    d = r.disturbance
    assert d is not None and not d.passed
    assert d.max_force_ratio < 200.0
    failed = [i for i, s in enumerate(d.survived_ratio) if s < 200.0]
    assert failed, d.survived_ratio
    # the ramp from zero agrees with the firm run, which survived its whole ramp (20 weights)
    assert firm.disturbance.max_force_ratio == pytest.approx(20.0)
    assert min(d.survived_ratio) >= 0.9 * firm.disturbance.max_force_ratio


def test_the_test_does_not_touch_the_trial(box_scene, firm):
    off = run_trial(
        None, None, BOX_TOP, "lift", 0, scene=box_scene, settings=TrialSettings(disturbance=False)
    )
    assert off.disturbance is None
    a, b = firm.to_dict(), off.to_dict()
    for d in (a, b):
        d.pop("wall_ms"), d.pop("disturbance")
    assert a == b  # same phases, same outcome, same slip: the pushes ran on a copy
    assert (firm.object_pos == off.object_pos).all()


def test_same_seed_same_disturbance_and_json(box_scene, firm):
    again = run_trial(None, None, BOX_TOP, "lift", 0, scene=box_scene)
    assert again.disturbance.to_dict() == firm.disturbance.to_dict()
    doc = json.loads(json.dumps(firm.to_dict()))["disturbance"]
    assert set(doc["shift_mm"]) == set(DIRECTIONS)
    assert doc["passed"] is True and math.isfinite(doc["max_force_ratio"])


def test_nothing_lifted_nothing_pushed(box_scene):
    empty = {g.name: g for g in SCRIPTED}["empty_air"].pose
    r = run_trial(None, None, empty, "lift", 0, scene=box_scene)
    assert not r.lifted and r.disturbance is None
