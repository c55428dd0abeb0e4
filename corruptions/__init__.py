"""viobench.corruptions: filled in by a later issue (see docs/ARCHITECTURE.md)."""
