"""Scale-out of `make dataset` and `make eval`: a local Ray head, a killed worker, a damaged file, a full disk.

The same tiny recipe is built serially and on Ray; scene files must be
identical (checksums), apart from the .blend, which Blender does not write
byte-identically (its mesh, map and scan outputs are). The same evaluation
run serially and on Ray, with one of its workers killed, must give the same
episodes. Every Ray process, of the head and of ``--ray-address local``,
listens on loopback only (read from the kernel's socket tables).
"""

from __future__ import annotations

import errno
import ipaddress
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from aclkit import stages
from aclkit import fileio
from orchestrate import build
from aclkit.executor import RAY_SINGLE_MACHINE_ENV, ExecutorConfig, run_tasks
from aclkit.recipe import recipe_path
from aclkit.scene_format import is_complete, read_build_failure

STAGES = ("scene", "scan")
NOT_BYTE_IDENTICAL = {"scene.blend", "build.json"}  # build.json: the stages' timings, a record of the run


def tiny_recipe(tmp_path: Path) -> Path:
    """The embedded ``tiny`` recipe (two one-room scenes), as a file of its own."""
    p = tmp_path / "tiny.yaml"
    shutil.copyfile(recipe_path("tiny"), p)
    return p


def checksums(dataset: Path) -> dict[str, dict[str, str]]:
    out = {}
    for scene in sorted((dataset / "scenes").iterdir()):
        if scene.name.startswith("."):
            continue
        files = fileio.read_json(scene / "manifest.json")["files"]
        out[scene.name] = {k: v["sha256"] for k, v in files.items() if Path(k).name not in NOT_BYTE_IDENTICAL}
    return out


@pytest.fixture(scope="module")
def serial(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("serial")
    results = build.build_dataset(tiny_recipe(root), root / "data", stages=STAGES)
    assert [r.status for r in results] == ["complete", "complete"]
    return root / "data"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_temp(tmp_path_factory) -> Path:
    """The Ray head's --temp-dir: its processes carry it on their command lines, which tells them apart."""
    return tmp_path_factory.mktemp("ray")


@pytest.fixture(scope="module")
def ray_head(ray_temp):
    """A Ray head on loopback, started the way a user starts a cluster's head node.

    Ray rewrites ``--node-ip-address=127.0.0.1`` to the machine's network address, and binds all interfaces,
    unless its single-machine mode is on (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``): then every process of the
    head binds 127.0.0.1 only. The executor connects to a loopback address in the same mode.
    """
    port = _free_port()
    # One authentication mode for head and client: a local ray.init() (e.g. the scale-out benchmark) leaves a
    # token in ~/.ray that a later `ray start` picks up while this process' client would not send it.
    auth = pytest.MonkeyPatch()
    auth.setenv("RAY_AUTH_MODE", "disabled")
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", RAY_SINGLE_MACHINE_ENV: "0"}
    ray_cli = Path(sys.executable).with_name("ray")
    address = f"127.0.0.1:{port}"
    try:
        # The client server's own port too: its default, 10001, is taken by any other head on the machine.
        subprocess.run([str(ray_cli), "start", "--head", f"--port={port}", "--node-ip-address=127.0.0.1",
                        f"--ray-client-server-port={_free_port()}", "--num-cpus=2", "--include-dashboard=false",
                        f"--temp-dir={ray_temp}", "--disable-usage-stats"],
                       check=True, capture_output=True, env=env, timeout=120)
        yield address
    finally:
        _stop_ray_head(ray_temp, address)  # not `ray stop`: that kills every Ray on the machine, a user's too
        auth.undo()


def _ray_head_pids(ray_temp: Path, address: str) -> set[int]:
    """The processes of the head started with ``ray_temp`` and GCS ``address``: those with either on their command
    line (GCS, raylet, monitors, the client server), and their descendants (agents, workers). Not this process."""
    parents, marked = {}, set()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode("utf-8", "replace")
            parents[int(proc.name)] = _parent(int(proc.name))
        except (OSError, ValueError, IndexError):
            continue
        if str(ray_temp) in cmdline or f"{address} " in cmdline or cmdline.endswith(address):
            marked.add(int(proc.name))
    marked.discard(os.getpid())
    pids, grew = set(marked), True
    while grew:
        more = {pid for pid, ppid in parents.items() if ppid in pids and pid not in pids and pid != os.getpid()}
        pids |= more
        grew = bool(more)
    return pids


def _stop_ray_head(ray_temp: Path, address: str) -> None:
    """SIGKILL (what ``ray stop --force`` sends) the head's own processes, by id."""
    for _ in range(3):  # a raylet may start a worker while its siblings die
        pids = _ray_head_pids(ray_temp, address)
        if not pids:
            return
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        time.sleep(0.5)


def _socket_inodes(pid: int) -> set[int]:
    inodes = set()
    try:
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            try:
                link = os.readlink(fd)
            except OSError:
                continue
            if link.startswith("socket:["):
                inodes.add(int(link[8:-1]))
    except OSError:
        pass
    return inodes


def _hex_address(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    """An address of /proc/net/{tcp,udp}[6]: 32-bit words, each in the machine's byte order."""
    raw = bytes.fromhex(text)
    if sys.byteorder == "little":
        raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    return ipaddress.ip_address(raw)


def listening_sockets(pids: set[int]) -> list[tuple[int, str, str, str]]:
    """``(pid, name, "tcp"|"udp", "address:port")`` for every listening TCP socket and bound, unconnected UDP socket
    that one of ``pids`` holds, from /proc/net/{tcp,tcp6,udp,udp6} (this network namespace, which Ray's processes
    share). ``name``: the process' title (Ray retitles its workers ``ray::<task>``), read now, while it lives."""
    owner = {inode: pid for pid in pids for inode in _socket_inodes(pid)}
    found = []
    for table in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            fields = line.split()
            local, remote, state, inode = fields[1], fields[2], fields[3], int(fields[9])
            if inode not in owner:
                continue
            if table.startswith("tcp") and state != "0A":  # TCP_LISTEN
                continue
            if table.startswith("udp") and int(remote.split(":")[1], 16) != 0:  # connected: talks to one peer only
                continue
            host, port = local.split(":")
            ip = _hex_address(host)
            mapped = getattr(ip, "ipv4_mapped", None)  # gRPC binds 127.0.0.1 as ::ffff:127.0.0.1
            found.append((owner[inode], table[:3], f"::ffff:{mapped}:{int(port, 16)}" if mapped else f"{ip}:{int(port, 16)}"))
    names = _process_names({pid for pid, _, _ in found})
    return sorted((pid, names[pid], proto, addr) for pid, proto, addr in found)


def _on_loopback(address: str) -> bool:
    ip = ipaddress.ip_address(address.rsplit(":", 1)[0])
    mapped = getattr(ip, "ipv4_mapped", None)
    return ip.is_loopback or bool(mapped and mapped.is_loopback)


def _process_names(pids) -> dict[int, str]:
    names = {}
    for pid in pids:
        try:
            argv0 = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode("utf-8", "replace")
            names[pid] = Path(argv0).name if argv0.startswith("/") else argv0
        except OSError:
            names[pid] = "?"
    return names


def _descendants(root: int) -> set[int]:
    parents = {}
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                parents[int(proc.name)] = _parent(int(proc.name))
            except (OSError, ValueError, IndexError):
                continue
    pids, grew = {root}, True
    while grew:
        more = {pid for pid, ppid in parents.items() if ppid in pids and pid not in pids}
        pids |= more
        grew = bool(more)
    return pids


def _parent(pid: int) -> int:
    stat = Path(f"/proc/{pid}/stat").read_text()
    return int(stat.rsplit(")", 1)[1].split()[1])  # the name in parentheses may hold spaces


def _started_under(pid: int, marker: Path, generations: int = 4) -> bool:
    """Whether ``pid`` or one of its nearest ancestors has ``marker`` (a test's own folder) on its command line.

    The watchers below kill processes by name; this keeps them to the test's own, never a build or an
    evaluation the user runs beside the suite (which a bare ``pgrep`` pattern would find and kill too).
    """
    for _ in range(generations):
        try:
            if str(marker) in Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode("utf-8", "replace"):
                return True
            pid = _parent(pid)
        except (OSError, ValueError, IndexError):
            return False
        if pid <= 1:
            return False
    return False


def _kill_first_scene_worker(stop: threading.Event, killed: list[int], marker: Path) -> None:
    """Wait for a Blender scene build of this test (under ``marker``), then SIGKILL it and the worker process
    that runs its task."""
    while not stop.is_set() and not killed:
        out = subprocess.run(["pgrep", "-f", "pipeline.build_scene"], capture_output=True, text=True).stdout.split()
        for pid in map(int, out):
            try:
                if not _started_under(pid, marker, generations=1):
                    continue
                parent = _parent(pid)
                os.kill(pid, signal.SIGKILL)
                os.kill(parent, signal.SIGKILL)
                killed.append(parent)
                return
            except (OSError, ValueError):
                continue
        time.sleep(0.2)


def test_ray_local_listens_on_loopback_only(tmp_path, monkeypatch):
    """``--ray-address local``: while its one task runs, no process of the private cluster (all are descendants of
    this driver) nor the driver itself listens on anything but loopback."""
    monkeypatch.setenv("RAY_AUTH_MODE", "disabled")  # no token left in ~/.ray for a later `ray start`
    monkeypatch.delenv(RAY_SINGLE_MACHINE_ENV, raising=False)  # the executor alone must choose loopback
    running, release = tmp_path / "running", tmp_path / "release"

    def hold(item: int) -> int:  # a closure: Ray pickles it by value, so the workers need not import this file
        Path(running).write_text(str(os.getpid()))
        deadline = time.monotonic() + 120
        while not Path(release).exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        return os.getpid()

    result: list = []
    task = threading.Thread(target=lambda: result.append(run_tasks(hold, [0], ExecutorConfig(
        workers=1, ray_address="local"), progress=False)), daemon=True)
    task.start()
    try:
        deadline = time.monotonic() + 120
        while not running.exists() and task.is_alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert running.exists(), "the local Ray never ran its task"
        sockets = listening_sockets(_descendants(os.getpid()))
    finally:
        release.write_text("go")
        task.join(timeout=120)
    assert result and result[0] == [int(running.read_text())] and result[0][0] != os.getpid()
    assert {"gcs_server", "raylet", "ray::hold"} <= {name for _, name, _, _ in sockets}, sockets
    assert all(_on_loopback(addr) for _, _, _, addr in sockets), sockets
    assert RAY_SINGLE_MACHINE_ENV not in os.environ, "the single-machine switch leaked out of the executor"


def test_ray_local_refuses_to_run_off_loopback(monkeypatch):
    """Should a Ray version stop honouring the single-machine switch, ``local`` stops rather than serve the network."""
    import ray
    from ray._private import ray_constants

    seen = {}

    def init(**kwargs):
        seen.update(kwargs, env=os.environ.get(RAY_SINGLE_MACHINE_ENV), flag=ray_constants.ENABLE_RAY_CLUSTER)

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", init)
    monkeypatch.setattr(ray, "shutdown", lambda: seen.setdefault("shut", True))
    monkeypatch.setattr(ray.util, "get_node_ip_address", lambda: "192.0.2.2")
    with pytest.raises(RuntimeError, match="refusing to run on a non-loopback address"):
        run_tasks(abs, [1], ExecutorConfig(ray_address="local"), progress=False)
    assert seen["address"] == "local" and seen["_node_ip_address"] == "127.0.0.1"
    assert seen["env"] == "0" and seen["flag"] is False and seen["shut"]


def test_ray_build_survives_a_killed_worker_and_matches_the_serial_build(tmp_path, serial, ray_head):
    stop, killed = threading.Event(), []
    watcher = threading.Thread(target=_kill_first_scene_worker, args=(stop, killed, tmp_path), daemon=True)
    watcher.start()
    try:
        results = build.build_dataset(tiny_recipe(tmp_path), tmp_path / "data", stages=STAGES,
                                      executor=ExecutorConfig(workers=2, ray_address=ray_head, retries=3))
    finally:
        stop.set()
        watcher.join()
    assert killed, "the test never caught a scene build to kill"
    assert [r.status for r in results] == ["complete", "complete"]
    assert checksums(tmp_path / "data") == checksums(serial)
    assert not build.verify_dataset(tmp_path / "data")

    # A damaged file: the next run notices the checksum and rebuilds that scene only.
    scene = tmp_path / "data" / "scenes" / "tiny-train-01"
    ply = scene / "mesh" / "scene.ply"
    ply.write_bytes(ply.read_bytes()[:-100])
    assert build.verify_dataset(tmp_path / "data")
    again = build.build_dataset(tiny_recipe(tmp_path), tmp_path / "data", stages=STAGES)
    assert [r.status for r in again] == ["skipped", "complete"]
    assert checksums(tmp_path / "data") == checksums(serial)


def _kill_first_eval_chunk(stop: threading.Event, killed: list[int], marker: Path) -> None:
    """SIGKILL the first worker of this test's Ray head (started with ``marker`` as its temp dir) seen running
    an evaluation chunk (Ray titles it ``ray::run_chunk``)."""
    while not stop.is_set() and not killed:
        out = subprocess.run(["pgrep", "-f", "ray::run_chunk"], capture_output=True, text=True).stdout.split()
        for pid in map(int, out):
            try:
                if not _started_under(pid, marker):
                    continue
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
            except OSError:
                continue
        time.sleep(0.02)


def test_ray_evaluation_survives_a_killed_worker_and_matches_the_serial_run(tmp_path, ray_head, ray_temp):
    from eval import protocol as P
    from eval.episodes import read_results
    from policy.fixtures.oracle_scene import build_oracle_dataset

    scene = P.dataset_scenes(build_oracle_dataset(tmp_path / "oracle", scenes=1, test_starts=6))[0]
    methods = ["random", "camera-descent-t1"]

    def evaluate(out: Path, **cfg) -> tuple[dict, dict]:
        config = P.EvalConfig(chunk_episodes=2, max_steps=8, **cfg)
        units = P.plan_units({"dense": [scene]}, methods, config, out)
        facts = P.run_units(units, config, out, progress=False)
        episodes = {u.method: [{k: v for k, v in e.to_json().items() if k not in ("wall_s", "cpu_s")}
                               for e in read_results(u.path)[1]] for u in units}
        return episodes, facts

    serial, _ = evaluate(tmp_path / "serial", workers=1)
    stop, killed = threading.Event(), []
    watcher = threading.Thread(target=_kill_first_eval_chunk, args=(stop, killed, ray_temp), daemon=True)
    watcher.start()
    try:
        on_ray, facts = evaluate(tmp_path / "ray", workers=2, ray_address=ray_head)
    finally:
        stop.set()
        watcher.join()
    assert killed, "the test never caught an evaluation chunk to kill"
    assert facts["ray_address"] == ray_head and facts["episodes_run"] == 2 * 6
    assert on_ray == serial
    assert not list((tmp_path / "ray" / ".parts").rglob("*.jsonl")), "part files are merged and removed"


def test_the_ray_head_and_its_client_listen_on_loopback_only(ray_head, ray_temp):
    """After the Ray tests above (workers and agents have all been up): every listening socket of the head's
    processes is on loopback. Its clients, those tests, could only have reached it on 127.0.0.1."""
    import ray

    sockets = listening_sockets(_ray_head_pids(ray_temp, ray_head))
    assert f"::ffff:{ray_head}" in {addr for _, name, _, addr in sockets if name == "gcs_server"}, sockets
    assert "raylet" in {name for _, name, _, _ in sockets}, sockets
    assert all(_on_loopback(addr) for _, _, _, addr in sockets), sockets
    assert not ray.is_initialized()


def _die_once(marker: str, item: int) -> int:
    if not Path(marker).exists():
        Path(marker).write_text("died")
        os.kill(os.getpid(), signal.SIGKILL)
    return os.getpid()


def test_local_pool_reruns_the_tasks_of_a_dead_worker(tmp_path):
    from functools import partial

    marker = tmp_path / "died"
    pids = run_tasks(partial(_die_once, str(marker)), [0, 1, 2], ExecutorConfig(workers=2, retries=2))
    assert marker.exists() and len(pids) == 3 and os.getpid() not in pids


def test_a_full_disk_fails_the_scene_clearly_and_leaves_no_half_written_scene(tmp_path, serial, monkeypatch):
    def full_disk(spec, recipe_file, work):
        (work / "half.txt").write_text("half")
        raise OSError(errno.ENOSPC, "No space left on device", str(work / "basis" / "scan.json"))

    monkeypatch.setitem(stages.SCENE_STAGES, "scan", full_disk)
    results = build.build_dataset(tiny_recipe(tmp_path), tmp_path / "data", stages=STAGES)
    assert [r.status for r in results] == ["failed", "failed"]
    assert "write error No space left on device" in results[0].detail and "scan.json" in results[0].detail
    scenes = tmp_path / "data" / "scenes"
    assert sorted(p.name for p in scenes.iterdir()) == [".tiny-train-00.partial", ".tiny-train-01.partial"]
    assert not (tmp_path / "data" / "manifest.json").exists()
    assert read_build_failure(scenes / "tiny-train-00").startswith("scan: write error No space left on device")
    monkeypatch.undo()  # space again: the rerun resumes at the failed stage and completes
    results = build.build_dataset(tiny_recipe(tmp_path), tmp_path / "data", stages=STAGES)
    assert [r.status for r in results] == ["complete", "complete"]
    assert all(is_complete(scenes / s) for s in ("tiny-train-00", "tiny-train-01"))


def test_the_kill_watchers_spare_processes_that_are_not_the_tests(tmp_path):
    """The watchers find their victims by name; a user's own build beside the suite must not be one."""
    nap = [sys.executable, "-c", "import time; print('up', flush=True); time.sleep(60)"]
    ours, other = (subprocess.Popen(nap + [arg], stdout=subprocess.PIPE, text=True)
                   for arg in (str(tmp_path / "data"), "elsewhere"))
    try:
        # Until a child has exec'd, its /proc cmdline is still pytest's; under load that window is long.
        assert ours.stdout.readline() == other.stdout.readline() == "up\n"
        assert _started_under(ours.pid, tmp_path, generations=1)
        assert not _started_under(other.pid, tmp_path)
    finally:
        for child in (ours, other):
            child.kill()
            child.wait()
            child.stdout.close()
