"""Placeholder until its owner fills it in."""

__all__ = []
