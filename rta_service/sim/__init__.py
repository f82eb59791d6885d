"""Closed-loop simulation of zoo scenarios (scan and loop modes), figures and the CLI."""

from rta_service.sim.runner import SimResult, simulate, simulate_batch, simulate_loop, simulate_scan

__all__ = ["SimResult", "simulate", "simulate_batch", "simulate_loop", "simulate_scan"]
