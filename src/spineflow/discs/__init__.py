"""Disc smoothing with a conforming (shared-node) interface to the vertebrae."""
