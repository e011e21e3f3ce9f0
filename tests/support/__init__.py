"""Helpers the tests share (scenes, configs, frames, a trained run, a Waymo segment); importable as
`support.NAME` because setup.cfg puts tests/ on the path."""
