"""Tests of the control package: the sequentially linearized MPC and the DWA planner."""
