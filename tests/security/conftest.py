"""Fixtures of the security tests: `rig`, the E2E rig of the CAN tests (tests/bridge/can/e2e_rig.py)."""

from __future__ import annotations

from tests.bridge.can.conftest import rig

__all__ = ["rig"]
