"""Regenerate the shipped MJCF files of the default finger: ``python -m softfinger_env.regenerate_model``."""

from __future__ import annotations

from .sim.mjcf import write_model_files

if __name__ == "__main__":
    for written in write_model_files():
        print(written)
