"""iol-gen sweep against what is not a Dask scheduler, against its own bounds and against being killed
(toolchain/sweeps.py; docs/sweep.md, docs/guarantees.md): every case a one-line error with exit 2, a bounded
memory, no process left behind."""
from __future__ import annotations

import http.server
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import tracemalloc
from concurrent.futures import FIRST_COMPLETED, Future, wait
from contextlib import contextmanager, suppress
from pathlib import Path

import dask
import distributed               # noqa: F401 - its configuration's defaults, before dask.config.set adds to them
import numpy as np
import pytest

import toolchain
from toolchain.analysis import analyze
from toolchain.api import EXAMPLE_PLANT
from toolchain.cli import main
from toolchain.errors import PlantError
from toolchain.fastloop import LANES
from toolchain.pipeline import design_for
from toolchain.sweeps import (CHUNK_RUNS, CHUNK_SAMPLES, MAX_RUNS, MAX_WORKERS, ParameterRange, chunk_runs, in_flight,
                              merge_envelopes, run_chunk, run_sweep, scheduler_address, sweep_job)

ROOT = Path(__file__).resolve().parent.parent
TIMEOUT = "2s"                      # Dask's connect timeout in these tests (distributed.comm.timeouts.connect)
GUARD = 60                          # s: a hang guard only; a bogus scheduler is refused within TIMEOUT
SHORT = {**EXAMPLE_PLANT, "simulation": {**EXAMPLE_PLANT["simulation"], "duration": 0.5}}


@pytest.fixture(scope="module")
def spring():
    plant = toolchain.plant_from_dict(SHORT)
    return plant, design_for(plant, analyze(plant), force=True)


@pytest.fixture
def spring_file(tmp_path):
    path = tmp_path / "spring.yaml"
    path.write_text(json.dumps(SHORT))
    return path


def small_job(spring, runs=8):
    return sweep_job(*spring, runs, [ParameterRange("m", 1.0, 3.0)])


def within(seconds, action):
    """action() in a thread, its result or its exception; a failure if it has not ended after `seconds`."""
    outcome = {}

    def run():
        try:
            outcome["value"] = action()
        except BaseException as exc:          # noqa: BLE001 - handed to the test
            outcome["error"] = exc
    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"still running after {seconds} s"
    if "error" in outcome:
        raise outcome["error"]
    return outcome["value"]


def refusal(job, address):
    """The PlantError of a sweep sent to `address`, with Dask's connect timeout at TIMEOUT."""
    def attempt():
        with dask.config.set({"distributed.comm.timeouts.connect": TIMEOUT}):
            run_sweep(job, scheduler=address)
    with pytest.raises(PlantError) as failure:
        within(GUARD, attempt)
    assert failure.value.key == "--scheduler"
    return failure.value


# ---------------------------------------------------------------- what answers at the address

@contextmanager
def http_server():
    """A tiny HTTP server on a free localhost port (it waits for a request line, as the dashboard does)."""
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"tcp://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


@contextmanager
def speaker(greeting: bytes, hang_up: bool = False):
    """A server on a free localhost port that says `greeting` to each connection at once, then listens (or
    hangs up)."""
    listener = socket.create_server(("127.0.0.1", 0))

    def serve():
        while True:
            try:
                connection, _ = listener.accept()
            except OSError:
                return
            with connection, suppress(OSError):            # the client may reset the connection
                connection.sendall(greeting)
                while not hang_up and connection.recv(65536):
                    pass
    threading.Thread(target=serve, daemon=True).start()
    try:
        yield f"tcp://127.0.0.1:{listener.getsockname()[1]}"
    finally:
        listener.close()


def test_an_http_server_is_no_scheduler(spring):
    """It waits for a request and Dask for its answer: both waited for minutes (Dask's handshake has no timeout)."""
    with http_server() as address:
        error = refusal(small_job(spring), address)
    assert str(error).startswith(f"<plant>: --scheduler: no Dask scheduler at {address}: nothing answered within 2 s")


@pytest.mark.parametrize("greeting", [
    b"HTTP/1.1 502 Bad Gateway\r\nContent-Length: 0\r\n\r\n",      # a proxy: Dask read it as 3.5e18 bytes to come
    b"SSH-2.0-OpenSSH_9.6\r\n",
    struct.pack("Q", 40) + b"\x00" * 40,                            # a plausible length, but no Dask frames
])
def test_a_server_that_speaks_first_is_no_scheduler(spring, greeting):
    with speaker(greeting) as address:
        error = refusal(small_job(spring), address)
    assert f"no Dask scheduler at {address}: what answers is not Dask (its first bytes: {greeting[:8]!r})" in str(error)


def test_a_server_that_hangs_up_and_a_closed_port(spring):
    with speaker(b"", hang_up=True) as address:
        assert str(refusal(small_job(spring), address)).endswith(": it closed the connection without a word")
    with socket.create_server(("127.0.0.1", 0)) as taken:
        address = f"tcp://127.0.0.1:{taken.getsockname()[1]}"
    assert str(refusal(small_job(spring), address)).endswith(f"no Dask scheduler at {address}: Connection refused")


def test_the_command_line_refuses_the_http_server_in_one_line(spring_file):
    with http_server() as address:
        result = subprocess.run([sys.executable, "-m", "toolchain", "sweep", str(spring_file), "--runs", "8",
                                 "--param", "m=1:3", "--scheduler", address], capture_output=True, text=True,
                                cwd=ROOT, timeout=GUARD,
                                env={**os.environ, "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": TIMEOUT})
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr == (f"iol-gen: error: {spring_file}: --scheduler: no Dask scheduler at {address}: nothing "
                             f"answered within 2 s (distributed.comm.timeouts.connect); a Dask scheduler answers at "
                             f"once: is this another server's port (the dashboard's), or a tls:// scheduler's?\n")


def test_a_dask_worker_is_no_scheduler_and_a_tcp_scheduler_runs_the_sweep(spring):
    """A worker speaks Dask too: the client's first request failed there with a TypeError (exit 3)."""
    from distributed import LocalCluster
    job = small_job(spring, runs=70)
    with LocalCluster(n_workers=1, processes=False, protocol="tcp://", host="127.0.0.1", threads_per_worker=1,
                      dashboard_address=None) as cluster:
        worker = next(iter(cluster.scheduler.workers))
        assert "a Dask Worker answers there, not a scheduler" in str(refusal(job, worker))
        with dask.config.set({"distributed.comm.timeouts.connect": TIMEOUT}):
            dask_result = within(GUARD, lambda: run_sweep(job, scheduler=cluster.scheduler_address))
    alone = run_sweep(job, workers=1)
    assert dask_result.engine == f"dask ({cluster.scheduler_address})"
    for name in ("parameters", "tracking_rms", "samples", "envelope"):
        assert np.array_equal(getattr(alone, name), getattr(dask_result, name), equal_nan=True)


def tls_files(folder: Path) -> dict[str, str]:
    """A CA and one certificate it signed (for the scheduler, the worker and the client alike)."""
    def openssl(*arguments):
        subprocess.run(["openssl", *arguments], check=True, capture_output=True, cwd=folder, timeout=GUARD)
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
            "-subj", "/CN=iol-gen test CA")
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "node.key", "-out", "node.csr", "-subj", "/CN=localhost")
    openssl("x509", "-req", "-in", "node.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out",
            "node.pem", "-days", "2")
    return {name: str(folder / file) for name, file in (("ca", "ca.pem"), ("cert", "node.pem"), ("key", "node.key"))}


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make certificates")
def test_a_tls_scheduler_with_dasks_tls_settings(spring, tmp_path):
    """docs/sweep.md's tls:// recipe: the client's certificate in distributed.comm.tls; without it, a clear refusal."""
    from distributed import LocalCluster
    from distributed.security import Security
    files = tls_files(tmp_path)
    security = Security(tls_ca_file=files["ca"], require_encryption=True,
                        **{f"tls_{role}_{part}": files[part] for role in ("scheduler", "worker", "client")
                           for part in ("cert", "key")})
    job = small_job(spring)
    with LocalCluster(n_workers=1, processes=False, protocol="tls://", host="127.0.0.1", threads_per_worker=1,
                      security=security, dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert "tls:// needs Dask's TLS settings" in str(refusal(job, address))
        settings = {"distributed.comm.tls.ca-file": files["ca"], "distributed.comm.tls.client.cert": files["cert"],
                    "distributed.comm.tls.client.key": files["key"], "distributed.comm.require-encryption": True,
                    "distributed.comm.timeouts.connect": TIMEOUT}
        with dask.config.set(settings):
            result = within(GUARD, lambda: run_sweep(job, scheduler=address))
            assert "requires encryption" in str(refusal(job, address.replace("tls://", "tcp://")))
    assert result.engine == f"dask ({address})"
    assert np.array_equal(result.tracking_rms, run_sweep(job, workers=1).tracking_rms)


@pytest.mark.parametrize("address, message", [
    ("nonsense://x", "'nonsense' is not the scheme of a Dask scheduler's address"),
    ("", "expected tcp://HOST:PORT or tls://HOST:PORT"),
    ("tcp://127.0.0.1", "expected tcp://HOST:PORT"),
    ("tcp://127.0.0.1:99999", "expected tcp://HOST:PORT or tls://HOST:PORT (PORT from 1 to 65535"),
    ("tls://:8786", "expected tcp://HOST:PORT"),
])
def test_a_malformed_scheduler_address_is_a_usage_error(spring_file, capsys, address, message):
    """nonsense://x and "" were internal errors (exit 3: Dask's ValueError)."""
    with pytest.raises(SystemExit) as exit_:
        main(["sweep", str(spring_file), "--runs", "4", "--scheduler", address])
    error = capsys.readouterr().err
    assert exit_.value.code == 2 and "argument --scheduler: " + message in error and "Traceback" not in error


def test_scheduler_addresses():
    assert scheduler_address("127.0.0.1:8786") == "tcp://127.0.0.1:8786"
    assert scheduler_address("tls://[::1]:8786") == "tls://[::1]:8786"
    assert scheduler_address("tcp://scheduler.example:8786") == "tcp://scheduler.example:8786"
    for text in ("ws://host:8786", "tcp://host:80a", "tcp://ho st:8786", "tcp://host:٨٧٨٦", "inproc://"):
        with pytest.raises(ValueError):
            scheduler_address(text)


# ---------------------------------------------------------------- bounds

def test_a_range_wider_than_the_double_range_is_refused(spring_file, capsys):
    """m=-1.7e308:1.7e308: numpy's uniform overflowed (OverflowError, exit 3)."""
    assert main(["sweep", str(spring_file), "--runs", "4", "--param", "m=-1.7e308:1.7e308", "--workers", "1"]) == 2
    error = capsys.readouterr().err
    assert error == (f"iol-gen: error: {spring_file}: --param: m=-1.7e+308:1.7e+308 is wider than the double range "
                     f"(HIGH - LOW overflows): give a narrower range\n")
    assert main(["sweep", str(spring_file), "--runs", "4", "--param", "m=-8e307:8e307", "--workers", "1",
                 "--json"]) == 0                                   # as wide as a double holds: it runs
    assert json.loads(capsys.readouterr().out)["runs"] == 4


def test_a_subnormal_range_end_is_a_usage_error(spring_file, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["sweep", str(spring_file), "--runs", "4", "--param", "m=1e-310:1"])
    error = capsys.readouterr().err
    assert exit_.value.code == 2 and "'1e-310' in 'm=1e-310:1' is below the range of a double" in error


@pytest.mark.parametrize("command", [["sweep", "--runs", "4"], ["report", "-o", "page.html", "--sweep-runs", "4"]])
def test_workers_are_bounded(spring_file, capsys, command):
    """--workers had no upper bound (a process per chunk was started, up to the chunks)."""
    words = [command[0], str(spring_file), *command[1:], "--workers", str(MAX_WORKERS + 1)]
    with pytest.raises(SystemExit) as exit_:
        main(words)
    assert exit_.value.code == 2
    assert f"argument --workers: must be a whole number from 1 to {MAX_WORKERS}, got '{MAX_WORKERS + 1}'" in \
        capsys.readouterr().err


def test_workers_are_bounded_from_python(spring):
    with pytest.raises(PlantError) as failure:
        run_sweep(small_job(spring), workers=10 ** 6)
    assert failure.value.key == "--workers" and f"from 1 to {MAX_WORKERS}" in str(failure.value)


def test_runs_and_the_sweeps_steps_are_bounded(spring):
    """--runs went up to 10^7; runs x samples x substeps had no bound (the time) and the memory grew with it."""
    with pytest.raises(PlantError, match=f"--runs: must be a whole number from 1 to {MAX_RUNS}, got {MAX_RUNS + 1}"):
        sweep_job(*spring, MAX_RUNS + 1, [])
    steps = 100 * 500 * 10                                          # runs x samples x substeps
    assert sweep_job(*spring, 100, [], max_sweep_steps=steps).runs == 100
    with pytest.raises(PlantError) as failure:
        sweep_job(*spring, 100, [], max_sweep_steps=steps - 1)
    assert failure.value.key == "--runs"
    assert str(failure.value).endswith(f"100 runs of 500 samples x 10 RK4 substeps are 5e+05 integration steps, more "
                                       f"than the bound of {steps - 1} for a sweep (raise it with --max-sweep-steps)")


def test_the_command_line_has_both_bounds(spring_file, tmp_path, capsys):
    """sweep had no --max-steps (its message for a long run named that option all the same)."""
    assert main(["sweep", str(spring_file), "--runs", "1000", "--max-sweep-steps", "1000"]) == 2
    assert "--runs: 1000 runs of 500 samples x 10 RK4 substeps are 5e+06 integration steps, more than the bound of " \
           "1000 for a sweep (raise it with --max-sweep-steps)" in capsys.readouterr().err
    long = tmp_path / "long.yaml"
    long.write_text(json.dumps({**SHORT, "simulation": {**SHORT["simulation"], "duration": 200.0}}))
    assert main(["sweep", str(long), "--runs", "1", "--workers", "1"]) == 2
    assert "--max-steps" in capsys.readouterr().err                # 200000 samples x 10 substeps > 10^6
    assert main(["sweep", str(long), "--runs", "1", "--workers", "1", "--max-steps", "2000000", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["samples"] == 200_000


def test_long_runs_go_in_smaller_chunks_with_the_same_numbers(spring):
    """A chunk keeps its runs' trajectories: at most CHUNK_SAMPLES run-samples, in whole groups of LANES runs."""
    assert chunk_runs(500) == CHUNK_RUNS and chunk_runs(20_000) == 24 and chunk_runs(10 ** 6) == LANES
    for samples in (1, 1000, 8192, 8193, 20_000, 65_536, 65_537, 10 ** 6):
        runs = chunk_runs(samples)
        assert runs % LANES == 0 and LANES <= runs <= CHUNK_RUNS
        assert runs * samples <= CHUNK_SAMPLES or runs == LANES
    plant = toolchain.with_values(spring[0], duration=20.0)
    job = sweep_job(plant, spring[1], 30, [ParameterRange("m", 1.0, 3.0)])
    swept, whole = run_sweep(job, workers=1), run_chunk(job, 0, 30)         # chunks of 24 and 6; one of 30
    for name in ("parameters", "tracking_rms", "tracking_max", "samples", "settled", "max_abs_input", "envelope"):
        assert np.array_equal(getattr(swept, name), getattr(whole, name), equal_nan=True)


def peak_bytes(job) -> int:
    tracemalloc.reset_peak()
    start = tracemalloc.get_traced_memory()[0]
    run_sweep(job, workers=1)
    return tracemalloc.get_traced_memory()[1] - start


def test_the_memory_does_not_grow_with_the_chunks(spring):
    """Every chunk and its envelope (6 x samples numbers) was kept to the end: 305 MB at 6400 runs of a 20 s plant.
    Now a chunk is merged when it arrives: 10 chunks of 4000 samples need what 3 need, but for the runs' numbers
    (about 100 bytes a run)."""
    plant = toolchain.with_values(spring[0], duration=4.0)
    jobs = [sweep_job(plant, spring[1], runs, [ParameterRange("m", 1.0, 3.0)]) for runs in (64, 3 * 64, 10 * 64)]
    tracemalloc.start()
    try:
        peak_bytes(jobs[0])                                                 # the loop compiled and loaded
        three, ten = peak_bytes(jobs[1]), peak_bytes(jobs[2])
    finally:
        tracemalloc.stop()
    envelope = 6 * 4000 * 8                                                 # one chunk's: 192 kB
    assert ten - three < envelope, (three, ten)                             # kept: 7 more envelopes, 1.3 MB


class Finished(Future):
    def __init__(self, value):
        super().__init__()
        self.set_result(value)


def test_chunks_in_flight_are_bounded():
    """The pool was sent every chunk at once and kept every finished one until the end."""
    outstanding, most = set(), [0]

    def submit(first, last):
        outstanding.add(first)
        most[0] = max(most[0], len(outstanding))
        return Finished((first, last))

    taken = []
    for first, last in in_flight(submit, lambda pending: wait(pending, return_when=FIRST_COMPLETED),
                                 [(i, i + 1) for i in range(100)], window=4):
        outstanding.discard(first)
        taken.append(first)
    assert sorted(taken) == list(range(100)) and most[0] == 4


def test_merging_envelopes_is_order_free():
    """Chunks arrive in any order: the merged envelope has the same bits (fmin(0.0, -0.0) is whichever came first)."""
    rng = np.random.default_rng(1)
    a, b = (rng.choice([-0.0, 0.0, np.nan, -1.5, 2.0], size=(3, 2, 400)) for _ in range(2))
    ab, ba = merge_envelopes(a, b), merge_envelopes(b, a)
    assert ab.tobytes() == ba.tobytes()
    both_zero = (a == 0) & (b == 0)
    assert np.all(np.signbit(ab[:, 0][both_zero[:, 0]]) == (np.signbit(a) | np.signbit(b))[:, 0][both_zero[:, 0]])
    assert np.array_equal(ab[:, 0], np.fmin(a[:, 0], b[:, 0]), equal_nan=True)
    assert np.array_equal(ab[:, 1], np.fmax(a[:, 1], b[:, 1]), equal_nan=True)


# ---------------------------------------------------------------- killed

def children(pid: int) -> list[int]:
    """The processes whose parent is `pid` (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if entry.name.isdigit() and int(fields[1]) == pid:
            found.append(int(entry.name))
    return found


def descendants(pid: int) -> set[int]:
    return {pid for child in children(pid) for pid in (child, *descendants(child))}


def running(pid: int) -> bool:
    """Whether `pid` exists and is not a zombie."""
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_the_workers_end_when_the_sweep_is_killed(tmp_path):
    """kill -9 of a sweep left its two workers (and the fork server) waiting for more work, 300 MB each, for good."""
    long = tmp_path / "long.yaml"
    long.write_text(json.dumps({**SHORT, "simulation": {**SHORT["simulation"], "duration": 20.0}}))
    sweep = subprocess.Popen([sys.executable, "-m", "toolchain", "sweep", str(long), "--runs", "5000", "--param",
                              "m=1:3", "--workers", "2"], cwd=ROOT, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    started: set[int] = set()
    try:
        deadline = time.monotonic() + GUARD
        while time.monotonic() < deadline and sweep.poll() is None and \
                sum(len(children(child)) for child in children(sweep.pid)) < 2:      # two workers under the fork server
            time.sleep(0.2)
        started = descendants(sweep.pid)
        assert sweep.poll() is None and len(started) >= 3, "the sweep ended, or has no workers yet"
        sweep.send_signal(signal.SIGKILL)
        sweep.wait(GUARD)
        deadline = time.monotonic() + GUARD
        while time.monotonic() < deadline and any(running(pid) for pid in started):
            time.sleep(0.2)
        assert [pid for pid in started if running(pid)] == []
    finally:
        for pid in started:
            if running(pid):
                os.kill(pid, signal.SIGKILL)
        if sweep.poll() is None:
            sweep.kill()


# ---------------------------------------------------------------- long texts in errors

@pytest.mark.parametrize("option, text", [
    ("--param", "m=" + "1" * 100_000 + "x:2"),
    ("--param", "m" * 100_000 + "=1:2"),
    ("--scheduler", "tcp://" + "h" * 100_000),
    ("--scheduler", "x" * 100_000 + "://h:1"),
], ids=["long number", "long name", "long host", "long scheme"])
def test_errors_cut_a_long_argument_short(spring_file, capsys, option, text):
    """An error quoted the argument whole (100,000 characters on one line)."""
    code = 2
    try:
        code = main(["sweep", str(spring_file), "--runs", "4", "--workers", "1", option, text])
    except SystemExit as exit_:
        code = exit_.code
    message = capsys.readouterr().err.splitlines()[-1]                  # after argparse's usage lines, if any
    assert code == 2 and len(message) < 400 and "… (100" in message
