"""Judging runs from their frames: the judge, the fault matrix, the lifecycle model, replay, recordings."""
