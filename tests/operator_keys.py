"""An operator's Ed25519 key pair for the tests (the `operator_key` fixture, tests/conftest.py):
its files as `lvd keygen` writes them, and signed engage-key payloads."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from bridge.wire.signed import CommandFields, CommandName, encode_command, public_key_base64, sign, write_key_pair


@dataclass
class OperatorKey:
    key_id: str
    private: Ed25519PrivateKey
    private_path: Path  # PEM, PKCS#8 (what `lvd engage --key` reads)
    public_path: Path  # PEM, SubjectPublicKeyInfo

    @classmethod
    def create(cls, folder: Path, key_id: str = "operator") -> OperatorKey:
        folder.mkdir(parents=True, exist_ok=True)
        private_path, public_path = folder / f"{key_id}.key", folder / f"{key_id}.pub"
        return cls(key_id, write_key_pair(private_path, public_path), private_path, public_path)

    @property
    def public_base64(self) -> str:
        return public_key_base64(self.private.public_key())

    def override(self, *, inline: bool = True) -> str:
        """The `--set` override that configures this key on the daemon (inline base64 or the PEM path)."""
        spec = self.public_base64 if inline else str(self.public_path)
        return f'engage.operator_keys={{"{self.key_id}": "{spec}"}}'

    def payload(
        self,
        vehicle: str,
        command: CommandName = "engage",
        *,
        counter: int | None = None,
        expires_in: float = 10.0,
        expires_at: float | None = None,
        key_id: str | None = None,
    ) -> bytes:
        """A signed command's bytes; the counter defaults to the wall clock in microseconds, the
        expiry to `expires_in` s from now."""
        fields = CommandFields(
            vehicle=vehicle,
            command=command,
            counter=time.time_ns() // 1000 if counter is None else counter,
            expires_at=time.time() + expires_in if expires_at is None else expires_at,
            key_id=key_id or self.key_id,
        )
        return encode_command(sign(fields, self.private))
