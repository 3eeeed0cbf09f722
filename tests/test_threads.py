"""Compute threads from the CPUs a process may use (msapr.model.threads), and the CPU
quota of a cgroup (msapr.storage.processes)."""

from __future__ import annotations

from msapr.cli.app import CPU_ENVIRONMENT, cpu_environment
from msapr.model.threads import WORKERS_PER_CORE, choose_threads
from msapr.storage.processes import _cgroup_quota, usable_cpus


def test_threads_come_from_the_usable_cpus_less_the_workers_share():
    assert choose_threads(0, workers=2, env={}, cpus=2.0)[0] == 2
    assert choose_threads(0, workers=WORKERS_PER_CORE, env={}, cpus=2.0)[0] == 1
    assert choose_threads(0, workers=8, env={}, cpus=16.0)[0] == 14
    assert choose_threads(0, workers=0, env={}, cpus=1.5)[0] == 1  # a fractional quota
    assert choose_threads(0, workers=40, env={}, cpus=4.0)[0] == 1  # never below one


def test_a_setting_or_the_environment_wins_and_ranks_share_a_node():
    assert choose_threads(3, workers=2, env={"OMP_NUM_THREADS": "1"}, cpus=2.0) == (3, "set")
    assert choose_threads(0, workers=2, env={"OMP_NUM_THREADS": "1"}, cpus=8.0)[0] == 1
    n, why = choose_threads(0, workers=0, env={"LOCAL_WORLD_SIZE": "4"}, cpus=16.0)
    assert n == 4 and "4 here" in why
    assert choose_threads(0, env={"OMP_NUM_THREADS": "x"}, cpus=2.0)[0] == 2  # unusable: ignored


def test_cgroup_quota_v2_and_v1(tmp_path):
    proc = tmp_path / "cgroup"
    root = tmp_path / "fs"
    (root / "job").mkdir(parents=True)
    proc.write_text("0::/job\n")
    (root / "job" / "cpu.max").write_text("150000 100000\n")
    assert _cgroup_quota(proc, root) == 1.5
    (root / "job" / "cpu.max").write_text("max 100000\n")
    assert _cgroup_quota(proc, root) is None

    proc.write_text("4:cpu,cpuacct:/pod\n1:name=systemd:/\n")
    v1 = root / "cpu" / "pod"
    v1.mkdir(parents=True)
    (v1 / "cpu.cfs_quota_us").write_text("200000\n")
    (v1 / "cpu.cfs_period_us").write_text("100000\n")
    assert _cgroup_quota(proc, root) == 2.0
    (v1 / "cpu.cfs_quota_us").write_text("-1\n")
    assert _cgroup_quota(proc, root) is None
    assert _cgroup_quota(tmp_path / "missing", root) is None
    assert usable_cpus() > 0


def test_the_command_sets_sleeping_waits_unless_told_otherwise():
    env = {"OMP_WAIT_POLICY": "ACTIVE"}
    added = cpu_environment(env)
    assert env["OMP_WAIT_POLICY"] == "ACTIVE" and "OMP_WAIT_POLICY" not in added
    assert env["KMP_BLOCKTIME"] == CPU_ENVIRONMENT["KMP_BLOCKTIME"]
