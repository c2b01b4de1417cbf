"""After the run: summaries, the verdict table, figures (reads tables; computes no metric)."""
from .summary import write_summary

__all__ = ["write_summary"]
