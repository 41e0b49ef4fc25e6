"""`lvd engage` (a signed engage/disengage, confirmed by the daemon) and `lvd keygen`.

`lvd engage --key alice.key` joins Zenoh as a client of the daemon's endpoint (a client receives
what the peer it connects to sees; a third peer would not get the daemon's status through another
peer), waits for the daemon's first `Status` (it is there, and our put will be routed), puts the
command signed with the operator's Ed25519 key on `lvd/<vehicle>/engage`, then waits for a status
whose `commands` name it (key id and counter): 0 when the daemon obeyed, 1 when it refused (its
reason on stderr) or did not answer within `--timeout`, 2 on bad arguments or keys.

The counter is the wall clock in microseconds: it grows from one invocation to the next without
any state on the operator's side (as long as that clock does not go back).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys
import time
from pathlib import Path
from typing import Any

import zenoh
from pydantic import ValidationError

from bridge.cli.client_session import client_settings
from bridge.cli.conventions import add_zenoh_endpoints
from bridge.daemon.supervisor import ENGAGE_SUFFIX
from bridge.wire.messages import CommandResult, Status, key_expr
from bridge.wire.signed import (
    CommandFields,
    CommandName,
    encode_command,
    load_private_key,
    public_key_base64,
    sign,
    write_key_pair,
)
from bridge.zenoh.pubsub import LatestSubscriber, SubscriberClosedError
from bridge.zenoh.session import ZenohSettings, open_session

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"  # the daemon's default listen endpoint
DEFAULT_VALIDITY_S = 10.0  # s a command stays valid (the daemon caps it: engage.command_max_validity_s)
DEFAULT_TIMEOUT_S = 5.0  # s for the daemon's status, then for its answer (it publishes at 1 Hz)
ENGAGED_STATE = "engaged"  # Status.state once engaged (a pending engage is confirmed by it)


def add_engage_commands(subparsers: Any) -> None:
    engage = subparsers.add_parser(
        "engage",
        help="ask a running daemon to engage (or --off: disengage), signed with an operator key",
        description="Signs the command with the operator's Ed25519 private key and waits for the daemon to "
        "confirm it on lvd/<vehicle>/status (exit 1 with its reason when refused or unanswered).",
    )
    engage.add_argument("--off", action="store_true", help="disengage instead (moving: a minimum-risk stop)")
    engage.add_argument("--vehicle", default="sim")
    add_zenoh_endpoints(
        engage, listen_help=None, connect_help=f"the daemon's Zenoh endpoint (default {DEFAULT_CONNECT})", repeat=False
    )
    engage.add_argument(
        "--config",
        type=Path,
        default=None,
        help="TOML or JSON file whose [zenoh] table is this client's session (mutual TLS: tls.*); "
        "--zenoh-connect replaces its endpoints",
    )
    engage.add_argument("--key", type=Path, default=None, help="the operator's private key (PEM; lvd keygen)")
    engage.add_argument(
        "--key-id", default=None, help="its id in the daemon's engage.operator_keys (default: file stem)"
    )
    engage.add_argument(
        "--validity", type=float, default=DEFAULT_VALIDITY_S, help=f"s the command stays valid ({DEFAULT_VALIDITY_S:g})"
    )
    engage.add_argument(
        "--timeout", type=float, default=DEFAULT_TIMEOUT_S, help=f"s to wait for the daemon ({DEFAULT_TIMEOUT_S:g})"
    )
    keygen = subparsers.add_parser("keygen", help="write an operator key pair for lvd engage")
    keygen.add_argument("--key-id", required=True, help="the key's id: writes <dir>/<id>.key and <dir>/<id>.pub")
    keygen.add_argument("--dir", type=Path, default=Path("."), help="where to write them (default: here)")


def run_engage_command(args: argparse.Namespace) -> int:
    return _keygen(args) if args.command == "keygen" else engage(args)


def _keygen(args: argparse.Namespace) -> int:
    try:
        CommandFields(vehicle="v", command="engage", counter=1, expires_at=1.0, key_id=args.key_id)
    except ValidationError:
        print(f"lvd keygen: key id {args.key_id!r}: 1-64 of A-Z a-z 0-9 _ . -", file=sys.stderr)
        return 2
    private, public = args.dir / f"{args.key_id}.key", args.dir / f"{args.key_id}.pub"
    try:
        key = write_key_pair(private, public)
    except OSError as exc:
        print(f"lvd keygen: {exc}", file=sys.stderr)
        return 2
    print(f"lvd keygen: private key {private} (mode 0600: keep it with the operator), public key {public}")
    print("daemon configuration (either form):")
    print("  [engage.operator_keys]")
    print(f'  {args.key_id} = "{public.resolve()}"')
    print(f'  {args.key_id} = "{public_key_base64(key.public_key())}"')
    return 0


def engage(args: argparse.Namespace) -> int:
    """Sign, send, and wait for the daemon's answer (see the module docstring for the exit codes)."""
    name: CommandName = "disengage" if args.off else "engage"
    if args.key is None:
        print("lvd engage: --key PATH is required: the operator's Ed25519 private key (lvd keygen)", file=sys.stderr)
        return 2
    if not (args.validity > 0 and args.timeout > 0):
        print("lvd engage: --validity and --timeout must be positive", file=sys.stderr)
        return 2
    problem = None
    try:
        key = load_private_key(args.key)
        key_expr(args.vehicle, Status)  # the vehicle name is one key chunk
        topic = f"lvd/{args.vehicle}/{ENGAGE_SUFFIX}"
        connect = None if args.zenoh_connect is None else [args.zenoh_connect]
        settings = client_settings(args.config, connect, default_connect=DEFAULT_CONNECT, mode="client")
        args.zenoh_connect = ", ".join(settings.connect)
        fields = CommandFields(
            vehicle=args.vehicle,
            command=name,
            counter=time.time_ns() // 1000,
            expires_at=time.time() + args.validity,
            key_id=args.key_id or args.key.stem,
        )
    except ValidationError as exc:
        problem = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
    except ValueError as exc:
        problem = str(exc)
    if problem is not None:
        print(f"lvd engage: {problem}", file=sys.stderr)
        return 2
    payload = encode_command(sign(fields, key))
    try:
        return asyncio.run(_send_and_wait(settings, args, topic, payload, fields))
    except KeyboardInterrupt:
        return 130


async def _send_and_wait(
    settings: ZenohSettings, args: argparse.Namespace, key: str, payload: bytes, fields: CommandFields
) -> int:
    where = f"lvd/{args.vehicle}/status at {args.zenoh_connect}"
    with contextlib.ExitStack() as stack:
        try:
            session = stack.enter_context(open_session(settings))
        except zenoh.ZError as exc:  # a client that reaches nobody
            print(f"lvd engage: cannot reach a daemon at {args.zenoh_connect}: {exc}", file=sys.stderr)
            return 1
        async with LatestSubscriber(session, args.vehicle, Status) as sub:
            try:
                await sub.next(args.timeout)  # the daemon is there (and routes to it exist)
            except (TimeoutError, SubscriberClosedError):
                print(f"lvd engage: no daemon publishing on {where} within {args.timeout:g} s", file=sys.stderr)
                return 1
            session.put(key, payload)
            result = await _answer(sub, fields, args.timeout)
    if result is None:
        print(
            f"lvd engage: {fields.command} sent to {key}, but the daemon did not answer it within {args.timeout:g} s "
            "(the access control may have dropped it)",
            file=sys.stderr,
        )
        return 1
    if result.outcome == "refused":
        print(f"lvd engage: {fields.command} refused by the daemon: {result.reason}", file=sys.stderr)
        return 1
    print(f"lvd engage: {fields.command} accepted by the daemon: {result.reason}")
    return 0


async def _answer(sub: LatestSubscriber[Status], fields: CommandFields, timeout: float) -> CommandResult | None:
    """The daemon's result for our command (a pending engage: accepted once the state is engaged,
    refused with the status's reasons if it is not by the deadline); None without an answer."""
    deadline = time.monotonic() + timeout
    pending: CommandResult | None = None
    while (left := deadline - time.monotonic()) > 0:
        try:
            status = await sub.next(left)
        except (TimeoutError, SubscriberClosedError):
            break
        if pending is not None:
            if status.state == ENGAGED_STATE:
                return pending.model_copy(update={"outcome": "accepted", "reason": "engaged after re-arming the ECUs"})
            continue
        ours = [c for c in status.commands if (c.key_id, c.counter) == (fields.key_id, fields.counter)]
        if not ours:
            continue
        if ours[-1].outcome != "pending":
            return ours[-1]
        pending = ours[-1]
    if pending is not None:
        latest = sub.latest
        why = "; ".join(latest.reasons) if latest is not None and latest.reasons else "not engaged in time"
        return pending.model_copy(update={"outcome": "refused", "reason": f"{pending.reason}; then {why}"})
    return None
