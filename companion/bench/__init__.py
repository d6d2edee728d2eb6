"""Benchmark helpers: the peer grid searches `companion bench` compares ours with, random missions, generated worlds
and their searches, and a real SITL autopilot started and ended by its pid."""
