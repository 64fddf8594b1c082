"""Cocktail: one small, robust, verifiable neural controller from several experts."""

__version__ = "0.1.0"
