"""Orchestration of the preprocessing stages (caching, resume, executors).

It composes :mod:`acapkit` functions and holds no geometry of its own.
"""
