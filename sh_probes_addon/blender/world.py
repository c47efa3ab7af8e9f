"""Placeholder until its owner fills it in."""

classes = ()
