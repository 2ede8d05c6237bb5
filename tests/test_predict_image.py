"""Predict images (service/predict_image.py): the published model's predictions, bit for bit."""
from __future__ import annotations

import pickle

import numpy as np
import pytest

from ffcomp.service.config import parse_fleet
from ffcomp.service.predict_image import IMAGE_VERSION, ImageModel, image_of
from ffcomp.service.robot import RobotSlot

FLEET = """
[classes.ssl]
preset = "ssl_omni"
[classes.ssl.settings]
min_samples = 50
[classes.trk]
preset = "tracked"
[classes.trk.settings]
min_samples = 50
[classes.bare]
preset = "ssl_omni"
[classes.bare.settings]
min_samples = 50
guard = false
residual_lam = 0.0
[classes.rls]
preset = "ssl_omni"
learner = "rls"
[robots]
default = "ssl"
[robots.patterns]
"trk*" = "trk"
"bare*" = "bare"
"rls*" = "rls"
"""


def _trained_slot(robot: str, samples: int, seed: int = 0) -> RobotSlot:
    cls = parse_fleet(FLEET).class_for(robot)
    slot = RobotSlot(robot, cls)
    comp, s = slot.working, cls.settings
    rng = np.random.default_rng(seed)
    for _ in range(samples):
        state = rng.uniform(-1, 1, s.n_in) * 0.5
        v = state[: s.n_axes]
        comp.learn(state, np.zeros(s.n_axes), 0.8 * v + 0.05 * np.sin(3 * v))
    slot.publish()
    return slot


@pytest.mark.parametrize("robot,samples", [("ssl-1", 600), ("ssl-2", 10), ("trk-1", 600), ("bare-1", 600)])
def test_an_image_predicts_what_the_published_model_predicts(robot: str, samples: int) -> None:
    slot = _trained_slot(robot, samples)
    pub = slot.published
    image = pickle.loads(pickle.dumps(image_of(pub)))  # as it crosses to the server's process
    model = ImageModel(image, slot.working)
    assert (model.n, model.model_size, model.frozen, model.version) == (pub.n, pub.model_size, pub.frozen, pub.version)
    assert model.trained == (samples >= 50)
    s = slot.cls.settings
    rng = np.random.default_rng(7)
    states = [rng.uniform(-2, 2, s.n_in) for _ in range(300)] + [np.zeros(s.n_in), np.full(s.n_in, 1e6)]
    states[5][: s.n_axes] = 0.0  # the Δv = 0 rule
    for state in states:
        assert model.predict_lists(state) == pub.predict_lists(state)


def test_a_learner_without_compiled_steps_has_no_image() -> None:
    assert image_of(_trained_slot("rls-1", 100).published) is None


def test_an_image_of_another_version_is_refused() -> None:
    slot = _trained_slot("ssl-3", 100)
    image = (IMAGE_VERSION + 1, *image_of(slot.published)[1:])
    with pytest.raises(ValueError, match="predict image version"):
        ImageModel(image, slot.working)


def test_an_image_shares_nothing_with_the_model_it_came_from() -> None:
    slot = _trained_slot("ssl-4", 600)
    model = ImageModel(image_of(slot.published), slot.working)
    state = np.array([0.4, -0.2, 0.3, 0.1, 0.0, 0.2])
    before = model.predict_lists(state)
    comp = slot.working  # learning goes on; the image keeps what was published
    for _ in range(200):
        comp.learn(state, np.zeros(3), np.array([0.1, 0.1, 0.1]))
    assert model.predict_lists(state) == before


def test_an_image_carries_its_own_constants() -> None:
    """A model restored with settings older than its class's (here: without guard and residual) predicts
    as it did, whatever the class's compensator the server holds."""
    slot = _trained_slot("bare-2", 600)
    template = _trained_slot("ssl-5", 10).working  # the class's settings: guard and residual on
    model = ImageModel(image_of(slot.published), template)
    rng = np.random.default_rng(3)
    for _ in range(100):
        state = rng.uniform(-1, 1, 6)
        assert model.predict_lists(state) == slot.published.predict_lists(state)
    with pytest.raises(ValueError, match="axes"):
        ImageModel(image_of(_trained_slot("trk-2", 100).published), template)
