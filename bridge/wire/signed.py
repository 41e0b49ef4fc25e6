"""Operator commands signed with Ed25519: engage / disengage, addressed to one vehicle.

The payload on `lvd/<vehicle>/engage` is a `SignedCommand` as compact JSON (UTF-8, at most
MAX_COMMAND_BYTES)::

    {"vehicle": "car1", "command": "engage", "counter": 1766534400123456,
     "expires_at": 1766534410.1, "key_id": "alice", "signature": "<base64 of 64 bytes>"}

The signature covers `signed_bytes`: the DOMAIN line, then the other five fields as JSON with
sorted keys and no spaces. The daemon rebuilds those bytes from the fields it parsed, so the signer
and the verifier never have to agree on whitespace or key order, only on the values. `counter`
must grow per key (the daemon refuses one not above the last it accepted: a replay); `expires_at`
is wall-clock seconds since the UNIX epoch. The operator's private key signs (`lvd engage --key`);
the daemon holds only public keys (`engage.operator_keys`). Keys: `cryptography`'s Ed25519.
"""

from __future__ import annotations

import base64
import binascii
import json
import os
from pathlib import Path
from typing import Annotated, Literal

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from pydantic import BaseModel, ConfigDict, Field, StrictInt, ValidationError

DOMAIN = b"lvd-nmpc operator command v1\n"  # signatures of other protocols never verify as ours
MAX_COMMAND_BYTES = 1024  # a command is ~250 bytes; anything much larger is refused unparsed
KEY_ID_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"
RAW_KEY_BYTES = 32  # an Ed25519 public key
SIGNATURE_BYTES = 64

CommandName = Literal["engage", "disengage"]
KeyId = Annotated[str, Field(pattern=KEY_ID_PATTERN)]


class CommandFields(BaseModel):
    """What the operator signs."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    # any text: a wrong or wildcard vehicle must parse so that it is refused as such, by name
    vehicle: str = Field(min_length=1, max_length=128)
    command: CommandName
    counter: StrictInt = Field(ge=1, le=2**63 - 1, description="grows per key; not above the last accepted: replay")
    expires_at: float = Field(gt=0.0, description="wall-clock s since the UNIX epoch after which it is refused")
    key_id: KeyId


class SignedCommand(CommandFields):
    signature: str = Field(min_length=1, max_length=128, description="Ed25519 over signed_bytes(), base64")


class CommandDecodeError(ValueError):
    """A payload that is not a signed command; `reason` is `unsigned`, `oversized` or `malformed`."""

    def __init__(self, reason: Literal["unsigned", "oversized", "malformed"], message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


def signed_bytes(fields: CommandFields) -> bytes:
    """The bytes the signature covers."""
    data = fields.model_dump(include=set(CommandFields.model_fields))
    return DOMAIN + json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def sign(fields: CommandFields, key: Ed25519PrivateKey) -> SignedCommand:
    signature = base64.b64encode(key.sign(signed_bytes(fields))).decode("ascii")
    return SignedCommand(**fields.model_dump(), signature=signature)


def verify(command: SignedCommand, key: Ed25519PublicKey) -> bool:
    """True when `command.signature` is `key`'s over the command's fields."""
    try:
        signature = base64.b64decode(command.signature, validate=True)
    except (binascii.Error, ValueError):
        return False
    if len(signature) != SIGNATURE_BYTES:
        return False
    try:
        key.verify(signature, signed_bytes(command))
    except InvalidSignature:
        return False
    return True


def encode_command(command: SignedCommand) -> bytes:
    return command.model_dump_json().encode()


def decode_command(payload: bytes) -> SignedCommand:
    """The command in `payload`; CommandDecodeError (only) for anything else."""
    if len(payload) > MAX_COMMAND_BYTES:
        raise CommandDecodeError("oversized", f"{len(payload)} bytes, at most {MAX_COMMAND_BYTES}")
    try:
        data = json.loads(payload)
    except (ValueError, UnicodeDecodeError):
        text = payload[:40].decode("utf-8", "replace")
        raise CommandDecodeError("unsigned", f"not a signed command (raw {text!r})") from None
    if not isinstance(data, dict) or "signature" not in data:
        raise CommandDecodeError("unsigned", "no signature")
    try:
        return SignedCommand.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "<root>"
        raise CommandDecodeError("malformed", f"{where}: {first['msg']}") from None


# -- keys ---------------------------------------------------------------------------------------


def public_key_base64(key: Ed25519PublicKey) -> str:
    """The raw 32-byte key in base64: the form `engage.operator_keys` also takes inline."""
    raw = key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return base64.b64encode(raw).decode("ascii")


def load_public_key(spec: str) -> Ed25519PublicKey:
    """An operator's public key from the configuration: the raw 32-byte key in base64, or the path
    of a PEM file (SubjectPublicKeyInfo, as `lvd keygen` writes). ValueError saying what is wrong."""
    try:
        raw = base64.b64decode(spec, validate=True)
    except (binascii.Error, ValueError):
        raw = b""
    if len(raw) == RAW_KEY_BYTES:
        return Ed25519PublicKey.from_public_bytes(raw)
    path = Path(spec).expanduser()
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(
            f"{spec!r} is neither a raw Ed25519 public key in base64 (32 bytes) nor a readable PEM file "
            f"({exc.strerror or exc})"
        ) from None
    try:
        key = serialization.load_pem_public_key(data)
    except ValueError:
        hint = " (that is a private key: configure the public one)" if b"PRIVATE KEY" in data else ""
        raise ValueError(f"{path}: not a PEM public key{hint}") from None
    if not isinstance(key, Ed25519PublicKey):
        raise ValueError(f"{path}: a {type(key).__name__.removeprefix('_')}, not an Ed25519 public key")
    return key


def load_private_key(path: Path) -> Ed25519PrivateKey:
    """The operator's private key (PEM, PKCS#8, unencrypted). ValueError saying what is wrong."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: {exc.strerror or exc}") from None
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{path}: not an unencrypted PEM private key ({exc})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise ValueError(f"{path}: not an Ed25519 private key")
    return key


def write_key_pair(private_path: Path, public_path: Path) -> Ed25519PrivateKey:
    """A new key pair: the private key as PKCS#8 PEM, created with mode 0600 (never over an existing
    file: FileExistsError), the public key as SubjectPublicKeyInfo PEM."""
    key = Ed25519PrivateKey.generate()
    private_pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    public_pem = key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    if public_path.exists():
        raise FileExistsError(f"{public_path} exists")
    fd = os.open(private_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as out:
        out.write(private_pem)
    public_path.write_bytes(public_pem)
    return key
