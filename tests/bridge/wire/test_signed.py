"""Signed operator commands: the signature covers every field, the decoder refuses what is not a
signed command with one error type, and keys load from base64 or PEM with errors that say why."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

from bridge.wire.signed import (
    MAX_COMMAND_BYTES,
    CommandDecodeError,
    CommandFields,
    SignedCommand,
    decode_command,
    encode_command,
    load_private_key,
    load_public_key,
    sign,
    verify,
    write_key_pair,
)
from tests.operator_keys import OperatorKey

FIELDS = CommandFields(vehicle="car1", command="engage", counter=7, expires_at=1_766_534_410.25, key_id="alice")


def test_a_signed_command_round_trips_and_verifies(operator_key: OperatorKey) -> None:
    command = sign(FIELDS, operator_key.private)
    decoded = decode_command(encode_command(command))
    assert decoded == command
    assert verify(decoded, operator_key.private.public_key())


@pytest.mark.parametrize(
    "change",
    [{"vehicle": "car2"}, {"command": "disengage"}, {"counter": 8}, {"expires_at": 1_766_534_999.0}, {"key_id": "bob"}],
)
def test_changing_any_signed_field_breaks_the_signature(operator_key: OperatorKey, change: dict[str, object]) -> None:
    command = sign(FIELDS, operator_key.private)
    forged = command.model_copy(update=change)
    assert not verify(forged, operator_key.private.public_key())


def test_another_key_and_a_garbled_signature_do_not_verify(operator_key: OperatorKey, tmp_path: Path) -> None:
    other = OperatorKey.create(tmp_path, "other")
    command = sign(FIELDS, operator_key.private)
    assert not verify(command, other.private.public_key())
    for signature in ("not base64!", "AAAA", command.signature[:-4] + "AAA="):
        assert not verify(command.model_copy(update={"signature": signature}), operator_key.private.public_key())


def test_the_signed_bytes_do_not_depend_on_json_layout(operator_key: OperatorKey) -> None:
    command = sign(FIELDS, operator_key.private)
    shuffled = json.dumps(dict(reversed(list(command.model_dump().items()))), indent=3).encode()
    assert verify(decode_command(shuffled), operator_key.private.public_key())


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"engage", "unsigned"),
        (b"disengage", "unsigned"),
        (b"\x00garbage\xff", "unsigned"),
        (b"[1, 2]", "unsigned"),
        (json.dumps({**FIELDS.model_dump()}).encode(), "unsigned"),  # no signature
        (json.dumps({**FIELDS.model_dump(), "signature": "AA==", "extra": 1}).encode(), "malformed"),
        (json.dumps({**FIELDS.model_dump(), "signature": "AA==", "counter": 7.0}).encode(), "malformed"),
        (json.dumps({**FIELDS.model_dump(), "signature": "AA==", "command": "reboot"}).encode(), "malformed"),
        (json.dumps({**FIELDS.model_dump(), "signature": "AA==", "key_id": "a/b"}).encode(), "malformed"),
        (b"{" + b" " * MAX_COMMAND_BYTES + b"}", "oversized"),
    ],
)
def test_what_is_not_a_signed_command_is_refused_by_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(CommandDecodeError) as error:
        decode_command(payload)
    assert error.value.reason == reason


def test_nan_expiry_is_malformed() -> None:
    text = encode_command(SignedCommand(**FIELDS.model_dump(), signature="AA==")).replace(b"1766534410.25", b"NaN")
    with pytest.raises(CommandDecodeError, match="malformed"):
        decode_command(text)


def test_public_keys_load_from_base64_and_pem(operator_key: OperatorKey) -> None:
    expected = operator_key.private.public_key()
    for spec in (operator_key.public_base64, str(operator_key.public_path)):
        assert load_public_key(spec) == expected


def test_bad_public_keys_say_why(operator_key: OperatorKey, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="neither a raw Ed25519 public key"):
        load_public_key(str(tmp_path / "missing.pub"))
    with pytest.raises(ValueError, match="neither a raw Ed25519 public key"):
        load_public_key("AAAA")  # base64, but 3 bytes
    with pytest.raises(ValueError, match="that is a private key"):
        load_public_key(str(operator_key.private_path))
    ec_key = tmp_path / "ec.pub"
    ec_key.write_bytes(
        ec.generate_private_key(ec.SECP256R1())
        .public_key()
        .public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    )
    with pytest.raises(ValueError, match="not an Ed25519 public key"):
        load_public_key(str(ec_key))
    garbage = tmp_path / "garbage.pub"
    garbage.write_text("hello")
    with pytest.raises(ValueError, match="not a PEM public key"):
        load_public_key(str(garbage))


def test_key_pairs_are_written_private_and_never_over_a_file(tmp_path: Path) -> None:
    key = write_key_pair(tmp_path / "a.key", tmp_path / "a.pub")
    assert stat.S_IMODE((tmp_path / "a.key").stat().st_mode) == 0o600
    assert load_private_key(tmp_path / "a.key").public_key() == key.public_key()
    assert load_public_key(str(tmp_path / "a.pub")) == key.public_key()
    with pytest.raises(FileExistsError):
        write_key_pair(tmp_path / "a.key", tmp_path / "b.pub")
    with pytest.raises(ValueError, match="not an unencrypted PEM private key"):
        load_private_key(tmp_path / "a.pub")
