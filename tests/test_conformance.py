"""Every learner in the registry passes the library's conformance checks
(``ffcomp.service.learners.checks``, river's check_estimator idea), one test per check and
learner; a learner whose module does not import fails loudly (no skips). And the checks can fail:
a learner that breaks a promise is caught, by name."""
from __future__ import annotations

import pytest

from ffcomp.service.errors import ConfigError
from ffcomp.service.learners import REGISTRY
from ffcomp.service.learners.checks import CASES, CHECKS, check_learner, check_predict_has_no_side_effect
from ffcomp.service.learners.rls import RLS

LEARNERS = sorted(REGISTRY)


def test_every_registered_learner_has_a_case() -> None:
    assert sorted(CASES) == LEARNERS


@pytest.mark.parametrize("check", CHECKS, ids=[c.__name__.removeprefix("check_") for c in CHECKS])
@pytest.mark.parametrize("name", LEARNERS)
def test_learner_passes(name: str, check) -> None:
    check(name, CASES[name])


class LeakyRLS(RLS):
    """Breaks a promise: predict moves the weights a little."""

    def predict(self, x):
        out = super().predict(x)
        self._W = self._W + 1e-9
        return out


def test_a_learner_with_a_side_effect_in_predict_fails_check_learner(monkeypatch) -> None:
    monkeypatch.setitem(REGISTRY, "rls", f"{__name__}:LeakyRLS")
    with pytest.raises(AssertionError, match="rls: predict changed the state"):
        check_predict_has_no_side_effect("rls", CASES["rls"])
    with pytest.raises(AssertionError, match=r"^rls: predict"):
        check_learner("rls")  # the first check already sees the drift


def test_a_learner_without_a_case_is_told_to_bring_one() -> None:
    with pytest.raises(ConfigError, match="LearnerCase"):
        check_learner("not-shipped")
