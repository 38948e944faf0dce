"""`hbvpr bag info BAG`: the topics of a ROS 1 / ROS 2 recording, with message counts and rates."""

from __future__ import annotations

from pathlib import Path

from .sourceargs import write_json


def add_parser(sub):
    p = sub.add_parser("bag", help="inspect a ROS bag (.bag, .db3, .mcap): image and position topics",
                       description="Inspect a ROS 1 (.bag) or ROS 2 (.db3/.mcap folder) recording read with "
                                   "rosbags (pip install 'hbvpr[ros]'): every topic with its message type, count "
                                   "and mean rate, marked when hbvpr can read it as images (--topic) or "
                                   "positions (--positions-topic).")
    bsub = p.add_subparsers(dest="bag_command", metavar="{info}")
    info = bsub.add_parser("info", help="list the topics with counts and rates",
                           description="List the recording's topics with type, count and rate (Hz).")
    info.add_argument("bag", type=Path, metavar="BAG")
    info.add_argument("--json", type=Path, metavar="FILE", help='write {"bag", "topics": [...]}')
    info.set_defaults(func=run_info)
    p.set_defaults(func=lambda args: p.error("choose an action: hbvpr bag info BAG"))
    return p


def run_info(args) -> int:
    from ..vpr.sources.rosbag import IMAGE_TYPES, POSITION_TYPES, bag_topics

    topics = bag_topics(args.bag)
    rows = []
    for t in topics:
        use = "images (--topic)" if t.msgtype in IMAGE_TYPES else (
            "positions (--positions-topic)" if t.msgtype in POSITION_TYPES else "")
        rows.append({"topic": t.topic, "msgtype": t.msgtype, "count": t.count, "rate_hz": round(t.rate_hz, 3),
                     "use": use})
    width = max([len(r["topic"]) for r in rows] + [5])
    twidth = max([len(r["msgtype"]) for r in rows] + [4])
    print(f"{args.bag}: {len(rows)} topics")
    print(f"  {'topic':<{width}}  {'type':<{twidth}}  {'count':>7}  {'rate Hz':>8}  hbvpr reads it as")
    for r in rows:
        print(f"  {r['topic']:<{width}}  {r['msgtype']:<{twidth}}  {r['count']:>7}  {r['rate_hz']:>8.2f}  {r['use']}")
    if args.json:
        write_json(args.json, {"bag": str(args.bag), "topics": rows})
    return 0
