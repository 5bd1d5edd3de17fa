"""One options contract for every backend: unknown keys refused with the known ones listed."""

import pytest

from roboeye.backends import embedder_class, scorer_class
from roboeye.backends.base import GeometricScorer, GlobalEmbedder
from roboeye.errors import OptionError

BACKENDS = [embedder_class("rootsift_vlad"), embedder_class("beit3"), scorer_class("sift_ransac"),
            scorer_class("vggt")]  # fmt: skip


@pytest.mark.parametrize("backend", BACKENDS, ids=lambda b: b.backend_id)
def test_an_unknown_option_is_refused_naming_the_known_ones(backend):
    with pytest.raises(OptionError) as refused:
        backend.from_options({"colour_wieght": 0.2})
    message = str(refused.value)
    assert f"the {backend.backend_id} backend has no option colour_wieght" in message
    assert all(name in message for name in backend.option_names())
    assert issubclass(backend, GlobalEmbedder | GeometricScorer)


def test_known_options_reach_the_backend():
    vlad = embedder_class("rootsift_vlad").from_options({"colour_weight": 0.25, "sift": {"long_side": 320}})
    assert vlad.config()["colour_weight"] == 0.25 and vlad.config()["sift"]["long_side"] == 320
    sift = scorer_class("sift_ransac").from_options({"ratio": 0.7})
    assert sift.config()["ratio"] == 0.7
    with pytest.raises(OptionError, match="SIFT has no setting long_sides; known: contrast_threshold"):
        embedder_class("rootsift_vlad").from_options({"sift": {"long_sides": 320}})
    with pytest.raises(ValueError, match="needs a checkpoint path"):
        scorer_class("vggt").from_options({})  # known keys, but the required one is missing
