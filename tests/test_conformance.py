"""The conformance suite over every registered estimator (sklearn's test_common idea)."""

import roacompare
from roacompare.testing import parametrize_with_checks

#: Hyperparameters that keep an estimator's conformance run CI-sized; every other
#: registered estimator runs with its defaults.
FAST_PARAMS: dict[str, dict] = {
    "neural": dict(pretrain_steps=100, outer_iters=6, inner_steps=10, batch_size=500, pretrain_batch=500),
}

ESTIMATORS = [
    roacompare.get_estimator(name, **FAST_PARAMS.get(name, {}))
    for name in roacompare.available_estimators(installed_only=True)
]


def test_builtins_registered():
    assert {"sampling", "quadratic"} <= set(roacompare.available_estimators())


@parametrize_with_checks(ESTIMATORS)
def test_conformance(estimator, check):
    check(estimator)
