"""The batch tools spell their shared options alike: --num-threads, and --two-way / --no-two-way as flags."""
from __future__ import annotations

from psmnet_core.experiments.evaluate import build_parser as eval_parser
from psmnet_core.infer_cli import build_parser as infer_parser
from psmnet_ros.replay import build_parser as replay_parser


def test_infer_replay_and_eval_take_num_threads_and_a_two_way_flag():
    a = infer_parser().parse_args(["p.jsonl", "--out", "o.jsonl", "--num-threads", "2", "--no-two-way"])
    b = replay_parser().parse_args(["bag", "--out", "o", "--num-threads", "2", "--no-two-way"])
    c = eval_parser().parse_args(["--data", "d", "--out", "o", "--num-threads", "2", "--two-way"])
    assert (a.num_threads, a.two_way) == (2, False) and (b.num_threads, b.two_way) == (2, False)
    assert (c.threads, c.two_way) == (2, "on")
    # on by default, as the estimator
    assert infer_parser().parse_args(["p.jsonl", "--out", "o.jsonl"]).two_way is True
    # eval's earlier spellings still work
    old = eval_parser().parse_args(["--data", "d", "--out", "o", "--threads", "1", "--two-way", "off"])
    assert (old.threads, old.two_way) == (1, "off")
    assert eval_parser().parse_args(["--data", "d", "--out", "o"]).two_way == "on"


def test_every_estimator_option_is_offered_alike_by_the_cli_tools_and_the_node():
    from psmnet_core.estimator_options import SPECS, EstimatorOptions, from_cli
    from psmnet_ros.node import PARAMETERS

    defaults = EstimatorOptions()
    infer = infer_parser().parse_args(["p.jsonl", "--out", "o.jsonl"])
    replay = replay_parser().parse_args(["bag", "--out", "o"])
    for name in SPECS:
        assert PARAMETERS[name][0] == getattr(defaults, name), name
        assert PARAMETERS[name][1].description == SPECS[name].help, name
        assert PARAMETERS[name][1].read_only == (not SPECS[name].runtime), name
    assert from_cli(infer) == defaults and from_cli(replay) == defaults
    chosen = ["--pose-refinement", "sp2", "--mask-threshold", "0.7", "--polygon-method", "douglas_peucker",
              "--backend", "onnxruntime", "--max-pose-translation-m", "20", "--no-two-way"]
    a = from_cli(infer_parser().parse_args(["p.jsonl", "--out", "o.jsonl", *chosen]))
    b = from_cli(replay_parser().parse_args(["bag", "--out", "o", *chosen]))
    assert a == b and a.changed_kwargs() == {"pose_refinement": "sp2", "mask_threshold": 0.7,
                                             "polygon_method": "douglas_peucker", "backend": "onnxruntime",
                                             "max_pose_translation_m": 20.0, "two_way": False}


def test_the_estimator_made_in_python_has_the_entry_points_defaults():
    """Entry points pass only the options a user changed (changed_kwargs), so the estimator's own defaults
    must be EstimatorOptions' or the node and psmnet-replay would run other settings than psmnet-infer."""
    import inspect

    from psmnet_core.estimator_options import EstimatorOptions
    from psmnet_core.inference import PSMNetEstimator

    params = inspect.signature(PSMNetEstimator.__init__).parameters
    for name, value in EstimatorOptions().estimator_kwargs().items():
        assert params[name].default == value, name
    assert params["device"].default == EstimatorOptions().device
