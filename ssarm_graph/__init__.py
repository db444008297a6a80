"""The node graph's tools: bringup, the wiping demo, the simulator-to-bag writer, precompile.

The top package: it imports ssarm_sim, ssarm_impedance and ssarm_force_estimator; nothing
imports it.
"""
