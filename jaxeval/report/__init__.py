"""Summaries, proportions with Wilson intervals, verdict tables."""
from .summary import summarise, wilson_interval, write_summary

__all__ = ["summarise", "wilson_interval", "write_summary"]
