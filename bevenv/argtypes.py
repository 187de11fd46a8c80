"""Argument types shared by every ``bevenv`` subcommand: each refuses bad text with a
message that says what is accepted, before any work starts."""

from __future__ import annotations

import argparse


def comma_list(text: str) -> list[str]:
    """``a,b, c`` -> ``["a", "b", "c"]`` (names or paths; empty items dropped)."""
    return [item.strip() for item in text.split(",") if item.strip()]


def seed(text: str) -> int:
    """A random seed: a non-negative integer (numpy and Gymnasium refuse negative ones)."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"a seed must be a non-negative integer, got {text!r}")
    return value


def seed_list(text: str) -> list[int]:
    return [seed(item) for item in comma_list(text)]


def positive_int(text: str) -> int:
    """A count: a positive integer."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def count_list(text: str) -> list[int]:
    """Comma-separated positive integers (worker counts, say)."""
    try:
        values = [int(item) for item in comma_list(text)]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, got {text!r}")
    return values


def image_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must look like 160x96 (width x height), got {text!r}") from None
    return w, h
