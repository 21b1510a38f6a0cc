"""Settings shared by the ``neural`` estimator's test files (tests/test_neural_*.py)."""

# Shortened training for the tests that check mechanics rather than quality.
FAST = dict(pretrain_steps=60, outer_iters=4, inner_steps=5, batch_size=300, pretrain_batch=300)

FAST_WARM_ITERS = 3  # the default warm_iters
