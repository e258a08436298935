"""sim/allocator.py: keep_freed_memory sets glibc's malloc so that a big freed block serves the next
request without faulting its pages in again (a process-state measure, the minor page faults, not a
timing), and the benchmark's two settings give the same bytes."""
import json
import platform
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import allocator_bench  # noqa: E402

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# three 128 MB temporaries made and freed ten times, as a paper-grid sub-step's N×3 arithmetic does
PROBE = """
import resource, sys, torch
from sim.allocator import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else False
x, y = torch.rand(10_700_000, 3), torch.rand(10_700_000, 3)
a = x + y; del a
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    a = x + y; b = a * 2; c = b + x; del a, b, c
print(kept, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


def _faults(mode: str) -> tuple[bool, int]:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True,
                         cwd=ROOT).stdout.split()
    return out[0] == "True", int(out[1])


@pytest.mark.skipif(not GLIBC, reason="glibc's malloc only")
def test_kept_memory_serves_the_next_big_block_without_faulting_it_in():
    kept, with_keep = _faults("keep")
    not_kept, system = _faults("system")
    assert kept and not not_kept
    # 30 blocks of 128 MB are 940k page faults as malloc comes, 345k kept (session 24)
    assert with_keep < 0.6 * system, (with_keep, system)


def test_the_cli_process_keeps_freed_memory(monkeypatch, capsys):
    import signal

    from liquidctl import cli

    calls = []
    monkeypatch.setattr(cli, "keep_freed_memory", lambda: calls.append(1) or True)
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        assert cli.main(["scenes"]) == 0 and calls == []    # called as a library: the caller's allocator
        monkeypatch.setattr(sys, "argv", ["liquidctl", "scenes"])
        assert cli.main() == 0 and calls == [1]             # the liquidctl process itself
    finally:                                                # main() installs its signal handlers
        for sig, handler in saved.items():
            signal.signal(sig, handler)
    assert "washer" in capsys.readouterr().out


def test_allocator_bench_gives_the_same_bytes_both_ways(tmp_path):
    out = tmp_path / "allocator.json"
    r = allocator_bench.main(["--scene", "dam3d", "--resolution", "16", "--steps", "1", "--rounds", "1",
                              "--threads", "1", "--out", str(out)])
    assert json.loads(out.read_text())["grid"] == r["grid"] == [16, 8, 8]
    assert r["set"] == GLIBC and r["system_over_keep"] > 0 and len(r["ms"]["keep"]) == 1


@pytest.mark.parametrize("argv", [["--steps", "0"], ["--rounds", "0"], ["--threads", "0"], ["--scene", "nowhere"],
                                  ["--resolution", "0"]])
def test_allocator_bench_bad_flags_are_exit_2(tmp_path, argv, capsys):
    with pytest.raises(SystemExit) as e:
        allocator_bench.main(argv + ["--out", str(tmp_path / "a.json")])
    assert e.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("allocator_bench.py: error: ")
    assert not (tmp_path / "a.json").exists()
