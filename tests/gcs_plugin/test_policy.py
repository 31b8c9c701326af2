"""Policy interface: h(.), its inverse, the fixed policy and the --policy registry."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_plugin.loop.policies import PolicyContext, make_policy, register_policy
from gcs_plugin.loop.policy import (
    W_MAX,
    W_MIN,
    FixedPolicy,
    Policy,
    StateControl,
    action_to_unit,
    parse_state_mask,
    unit_to_action,
)
from gcs_plugin.types import AcousticState, Action

STATE = AcousticState(Q=0.9, D=0.1, C_clo=0.95, xi_bar=0.7)


def test_h_maps_unit_corners_to_window_bounds() -> None:
    assert unit_to_action(np.array([0.0, 0.0])) == Action(W=W_MIN, alpha=0.0)
    assert unit_to_action(np.array([1.0, 1.0])) == Action(W=W_MAX, alpha=1.0)
    a = unit_to_action(np.array([0.5, 0.25]))
    assert pytest.approx(W_MIN + 0.5 * (W_MAX - W_MIN)) == a.W and a.alpha == 0.25


def test_h_clips_and_inverts() -> None:
    assert unit_to_action(np.array([1.7, -0.2])) == Action(W=W_MAX, alpha=0.0)
    rng = np.random.default_rng(0)
    for u in rng.uniform(0, 1, (20, 2)):
        np.testing.assert_allclose(action_to_unit(unit_to_action(u)), u, atol=1e-12)


def test_h_rejects_bad_shapes_and_values() -> None:
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        unit_to_action(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        unit_to_action(np.array([np.nan, 0.5]))
    with pytest.raises(ValueError, match="outside"):
        action_to_unit(Action(W=5.0, alpha=0.5))


def test_fixed_policy_and_spec() -> None:
    p = make_policy("fixed:0.5", PolicyContext(alpha=0.3))
    assert isinstance(p, FixedPolicy)
    assert p.act(STATE) == Action(W=0.5, alpha=0.3)
    assert make_policy("fixed:1.0").act(STATE) == Action(W=1.0, alpha=1.0)


@pytest.mark.parametrize("spec, msg", [("fixed", "needs a window"), ("fixed:abc", "not a number"),
                                       ("fixed:9", "outside"), ("nosuch", "unknown policy")])
def test_bad_specs_name_the_problem(spec: str, msg: str) -> None:
    with pytest.raises(ValueError, match=msg):
        make_policy(spec)


def test_registry_is_extensible() -> None:
    class Half(Policy):
        def act(self, state: AcousticState) -> Action:
            return unit_to_action(np.array([state.Q, 0.5]))

    register_policy("core-test-half", lambda arg, ctx: Half())
    assert pytest.approx(W_MIN + 0.9 * 1.9) == make_policy("core-test-half").act(STATE).W


def test_state_control_masks_clips_and_fixes_alpha() -> None:
    ctl = StateControl(mask=(True, False, True, False), mask_value=0.5, feature_control=False)
    got = ctl.apply(np.array([[1.5, 0.2, -0.1, 0.9], [0.3, 0.4, 0.6, 0.7]]))
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, np.array([[1.0, 0.5, 0.0, 0.5], [0.3, 0.5, 0.6, 0.5]],
                                                dtype=np.float32))
    np.testing.assert_array_equal(ctl.apply(np.array([0.1, 0.2, 0.3, 0.4])),
                                  np.array([0.1, 0.5, 0.3, 0.5], dtype=np.float32))
    assert ctl.alpha(0.2) == 1.0 and StateControl().alpha(0.2) == 0.2
    with pytest.raises(ValueError, match=r"shape \(S,\) or \(B, S\) with S = 4, got \(2, 3\)"):
        ctl.apply(np.zeros((2, 3)))


def test_state_control_round_trips_through_a_card() -> None:
    ctl = StateControl(mask=parse_state_mask("q, x"), mask_value=0.0, feature_control=False)
    assert ctl.mask == (True, False, False, True)
    assert StateControl.from_card(ctl.to_card()) == ctl
    assert StateControl.from_card({}) == StateControl()
    with pytest.raises(ValueError, match="a.json: state_mask needs 4 flags, got \\[True, False\\]"):
        StateControl.from_card({"state_mask": [True, False]}, where="a.json")
    with pytest.raises(ValueError, match="mask_value must be in \\[0, 1\\], got 2.0"):
        StateControl.from_card({"mask_value": 2})
    with pytest.raises(ValueError, match="'Z' is not one of Q, D, C, X"):
        parse_state_mask("Q,Z")
