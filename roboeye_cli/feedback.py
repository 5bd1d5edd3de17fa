"""``roboeye feedback record|export``: exception-station feedback through Admin, and out of the store."""

from __future__ import annotations

import argparse
import socket
import uuid
from datetime import UTC, datetime
from pathlib import Path

VERDICTS = ("unspecified", "identified", "ambiguous", "not_in_catalog")


def _cmd_record(args: argparse.Namespace) -> int:
    from roboeye.answers import Verdict
    from roboeye.feedback import AnswerSeen, Feedback
    from services.common.admin_client import AdminClient
    from services.common.tls import ChannelTls

    tls = ChannelTls(args.ca, args.cert, args.key, args.server_name) if args.ca else None
    feedback = Feedback(
        views=tuple(p.read_bytes() for p in args.views),
        answer=AnswerSeen(
            args.catalog_version or "", tuple(args.answered or ()), Verdict(args.verdict), args.confidence
        ),
        true_item_id=args.true_item,
        new_item=args.new_item,
        station_id=args.station or socket.gethostname(),
        request_id=args.request_id or str(uuid.uuid4()),  # the same on the client's retries
    )
    client = AdminClient(args.admin, tls=tls)
    try:
        receipt = client.record_feedback(feedback)
    finally:
        client.close()
    print(f"{'recorded' if receipt.created else 'already recorded'}: feedback record {receipt.record_id}")
    return 0


def parse_time(text: str) -> float:
    """ISO 8601 (``2026-12-01``, ``2026-12-01T08:00:00+01:00``; no zone: UTC) as Unix time."""
    try:
        moment = datetime.fromisoformat(text)
    except ValueError:
        raise ValueError(
            f"--since {text!r} is not an ISO 8601 date or time (e.g. 2026-12-01T08:00:00Z)"
        ) from None
    return (moment if moment.tzinfo else moment.replace(tzinfo=UTC)).timestamp()


def _cmd_export(args: argparse.Namespace) -> int:
    from indexer.feedback_export import CATALOG_ADDITIONS, QUERIES_FEEDBACK, export_feedback
    from roboeye.feedback import open_store

    since = parse_time(args.since) if args.since else None
    store = open_store(args.store, create=False)
    try:
        counts = export_feedback(store, args.out, since)
    finally:
        store.close()
    additions, queries = args.out / CATALOG_ADDITIONS, args.out / QUERIES_FEEDBACK
    print(
        f"{counts.records} records: {counts.new_item_views} new-item views in {additions}, "
        f"{counts.query_views} labelled views in {queries} ({counts.images_written} images written)"
    )
    return 0


def add_commands(commands: argparse._SubParsersAction) -> None:
    feedback = commands.add_parser(
        "feedback", help="exception-station feedback: record it through Admin, export it for the catalog"
    ).add_subparsers(dest="action", required=True)
    record = feedback.add_parser("record", help="record what a person said an item is (Admin.RecordFeedback)")
    record.add_argument("--admin", required=True, help="HOST:PORT of the embed-gate's Admin listener")
    record.add_argument(
        "--views", type=Path, nargs="+", required=True, help="the 1 to 3 views the robot sent"
    )
    record.add_argument(
        "--true-item", required=True, help="the item it is (with --new-item: the id it will have)"
    )
    record.add_argument("--new-item", action="store_true", help="the catalog lacks the item: add its views")
    record.add_argument("--answered", nargs="*", metavar="ID", help="the answer's item ids, in answer order")
    record.add_argument("--verdict", choices=VERDICTS, default="unspecified", help="the answer's verdict")
    record.add_argument("--confidence", type=float, help="the answer's confidence")
    record.add_argument(
        "--catalog-version", help="the catalog version that answered (default: the one served now)"
    )
    record.add_argument("--station", help="exception station id (default: this host's name)")
    record.add_argument("--request-id", help="the record's request id, to retry safely (default: a new UUID)")
    record.add_argument("--ca", type=Path, help="PEM CA of the Admin listener: connect with TLS")
    record.add_argument(
        "--cert", type=Path, help="client certificate (mutual TLS; its name on --admin-allow)"
    )
    record.add_argument("--key", type=Path, help="private key for --cert")
    record.add_argument("--server-name", help="name to check in the Admin listener's certificate")
    record.set_defaults(func=_cmd_record)
    export = feedback.add_parser(
        "export",
        help="write catalog_additions.csv (for index add) and queries_feedback.csv (for gate train) with "
        "their images",
    )
    export.add_argument(
        "--store", required=True, help="the feedback store: sqlite:///PATH or postgresql://..."
    )
    export.add_argument("--out", type=Path, required=True, help="folder for the CSVs and images/")
    export.add_argument("--since", help="only records from this ISO 8601 time on (no zone: UTC)")
    export.set_defaults(func=_cmd_export)
