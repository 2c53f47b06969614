"""Camera-size raw panoramas between two processes over Fast DDS, best-effort QoS, as a camera driver sends them.

The node runs in one process and a camera-side client in another (scripts/bench_node.py serve / client),
both with or both without the shipped profile config/fastdds_large_images.xml. Each run takes ~15 s.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

pytest.importorskip("rclpy")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import bench_node  # noqa: E402

RMW = os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
pytestmark = pytest.mark.skipif(RMW != "rmw_fastrtps_cpp",
                                reason=f"the shipped profile is for Fast DDS; RMW_IMPLEMENTATION is {RMW}")


def _domain(k: int) -> int:
    return 60 + (os.getpid() * 3 + k) % 50  # a domain of its own per run: parallel runs never meet


def test_profile_is_valid_xml_with_a_large_segment_and_udp():
    import xml.etree.ElementTree as ET

    ns = {"p": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    root = ET.parse(bench_node.PROFILE).getroot()
    kinds = {d.findtext("p:transport_id", namespaces=ns): d for d in root.iterfind(".//p:transport_descriptor", ns)}
    shm = [d for d in kinds.values() if d.findtext("p:type", namespaces=ns) == "SHM"]
    assert len(shm) == 1 and int(shm[0].findtext("p:segment_size", namespaces=ns)) >= 8 * 2048 * 1024 * 3
    assert any(d.findtext("p:type", namespaces=ns) == "UDPv4" for d in kinds.values()), "other hosts need UDP"
    used = [t.text for t in root.iterfind(".//p:participant/p:rtps/p:userTransports/p:transport_id", ns)]
    assert set(used) == set(kinds)
    participant = root.find(".//p:participant", ns)
    assert participant.get("is_default_profile") == "true"


def test_2048x1024_raw_best_effort_with_the_profile_every_pair_is_answered():
    r = bench_node.run_two_processes(2048, "raw", "best_effort", pairs=5, profile=True, domain=_domain(0), wait=15.0)
    d = r["diagnostics"]
    assert r["answered"] == r["sent"] == 5, (r["answered"], d, r["node_warnings"])
    assert d["lost_total"] == "0" and d["received/anchor"] == d["received/secondary"] == "5", d


def test_2048x1024_raw_best_effort_without_the_profile_losses_are_reported():
    r = bench_node.run_two_processes(2048, "raw", "best_effort", pairs=5, profile=False, domain=_domain(1), wait=3.0)
    d = r["diagnostics"]
    if d.get("message_lost_supported") == "no":
        pytest.skip("this RMW does not report lost messages (the node says so in /diagnostics)")
    if r["answered"] == r["sent"]:
        pytest.skip("every image arrived without the profile on this machine: nothing was lost to report")
    assert int(d["lost_total"]) > 0, (r["answered"], d)
    assert int(d["lost/anchor"]) + int(d["received/anchor"]) <= 5
    warned = " ".join(r["node_warnings"])
    assert "lost in transport" in warned and "fastdds_large_images.xml" in warned, r["node_warnings"]
