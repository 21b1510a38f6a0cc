"""Declarative experiment specs (TOML), one per table or figure of the paper.

Data only: :mod:`roacompare.runner` reads and validates them.
"""
