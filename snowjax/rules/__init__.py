"""Bond rules: one interface (:mod:`.base`), an exact and a smooth implementation."""

from .base import BondRule
from .exact import ExactRule
from .smooth import SmoothRule


def make_rule(name: str, width: float = 0.05):
    """Rule by name: "exact" or "smooth" (with relative ``width``)."""
    if name == "exact":
        return ExactRule()
    if name == "smooth":
        if not width > 0:
            raise ValueError(f"smooth-rule width must be > 0, got {width}")
        return SmoothRule(width)
    raise ValueError(f"unknown bond rule {name!r}; allowed: 'exact', 'smooth'")


__all__ = ["BondRule", "ExactRule", "SmoothRule", "make_rule"]
