"""Concrete models."""

from .tunnel import tunnel

__all__ = ["tunnel"]
