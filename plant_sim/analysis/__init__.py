"""Analyses of the suspension model: Poincaré sections, motion classification, Lyapunov exponents,
bifurcation sweeps, parameter ranges, feedback-gain maps and the paper reproduction report.

Import the submodules directly (``from plant_sim.analysis.classify import classify_series``); this
package imports nothing heavy at import time.
"""
