"""The batch tools spell their shared options alike: --num-threads, and --two-way as a flag."""
from __future__ import annotations

from psmnet_core.evaluate import build_parser as eval_parser
from psmnet_core.infer_cli import build_parser as infer_parser
from psmnet_ros.replay import build_parser as replay_parser


def test_infer_replay_and_eval_take_num_threads_and_a_two_way_flag():
    a = infer_parser().parse_args(["p.jsonl", "--out", "o.jsonl", "--num-threads", "2", "--two-way"])
    b = replay_parser().parse_args(["bag", "--out", "o", "--num-threads", "2", "--two-way"])
    c = eval_parser().parse_args(["--data", "d", "--out", "o", "--num-threads", "2", "--two-way"])
    assert (a.num_threads, a.two_way) == (2, True) and (b.num_threads, b.two_way) == (2, True)
    assert (c.threads, c.two_way) == (2, "on")
    # eval's earlier spellings still work
    old = eval_parser().parse_args(["--data", "d", "--out", "o", "--threads", "1", "--two-way", "off"])
    assert (old.threads, old.two_way) == (1, "off")
    assert eval_parser().parse_args(["--data", "d", "--out", "o"]).two_way == "off"
