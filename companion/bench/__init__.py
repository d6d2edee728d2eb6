"""Benchmark helpers: the peer grid searches `companion bench` compares ours with, and random missions."""
