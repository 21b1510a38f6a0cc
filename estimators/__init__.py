"""Built-in ROA estimators. They use only roacompare's public API and reach the
framework through the ``roacompare.estimators`` entry-point group, like any plug-in."""
