"""The touch audit: which of an expert's contacts the skin feels."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco")

from univlat.sim.touch_audit import EpisodeContacts, audit_expert, summarise


def test_steps_are_pooled_per_body_and_for_the_robot_by_hand():
    # 6 steps: the forearm (skin: left_arm) touches in steps 0-2, its skin lit in 1-3; the
    # wrist (no skin) touches in steps 2-4; nothing in step 5
    ep = EpisodeContacts(
        forces={"left_elbow_link": np.array([5.0, 6.0, 7.0, 0.5, 0.0, 0.0]),
                "left_wrist_yaw_link": np.array([0.0, 0.0, 3.0, 4.0, 2.0, 0.0])},
        device_of={"left_elbow_link": "left_arm"},
        above={"left_arm": np.array([0.0, 9.0, 12.0, 8.0, 1.0, 0.0])})
    a = summarise("sweeping", [0, 1], [ep, ep])
    assert (a.steps, a.contact_steps) == (12, 10)
    assert a.unsensed_only_steps == 4  # steps 3 and 4 of each episode
    assert a.felt_steps == 4  # steps 1 and 2
    fore, wrist = a.bodies
    assert (fore.body, fore.device, fore.steps, fore.median_n, fore.lit_steps) == (
        "left_elbow_link", "left_arm", 6, 6.0, 4)
    assert (wrist.body, wrist.device, wrist.steps, wrist.lit_steps) == (
        "left_wrist_yaw_link", None, 6, 0)


def test_back_taps_toucher_is_felt_on_the_torso():
    a = audit_expert("backtap", [0])
    assert a.contact_steps > 100 and a.unsensed_only_steps == 0
    torso = {b.body: b for b in a.bodies}["torso_link"]
    assert torso.device == "torso" and torso.lit_steps >= 0.95 * torso.steps


def test_baskets_sleeves_feel_the_basket_and_its_wrists_carry_no_skin():
    bodies = {b.body: b for b in audit_expert("basket", [0]).bodies}
    for side in ("left", "right"):
        sleeve = bodies[f"{side}_elbow_link"]
        assert sleeve.device == f"{side}_arm" and sleeve.lit_steps >= 0.95 * sleeve.steps
    assert bodies["right_wrist_yaw_link"].device is None


def test_an_unknown_body_to_audit_against_is_named():
    with pytest.raises(ValueError, match="no body 'nothing' in the sweeping scene"):
        audit_expert("sweeping", [0], others=["nothing"])
