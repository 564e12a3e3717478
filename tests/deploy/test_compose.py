"""The deployment files agree with the services they run and with the mesh's rules.

Two kinds of check (docs/deployment.md, "How the tests check the files"):

* ``docker-compose`` (v1.29, Debian's package; ``.ci/run`` installs it) validates and resolves
  every file the way ``docker compose up`` would, including the combination with the hub
  overlay and the refusal of a camera PC's file when a required variable is missing. Skipped
  only when the binary is absent. No Docker engine is needed: ``config`` never talks to one.
* Pure Python (PyYAML): every command runs an existing service module, every mounted path and
  the Dockerfile exist, every ``FUSIONKIT_*`` variable is a documented one, every service runs
  under an init process with explicit endpoints and multicast off, and the settings a
  container's environment resolves to (through the services' own option parsing) are the
  intended Zenoh config.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: Variables a service reads (the spec's "Common env" and kinect-capture's).
SERVICE_ENV = frozenset(
    {
        "FUSIONKIT_ZENOH_CONFIG",
        "FUSIONKIT_MODE",
        "FUSIONKIT_LISTEN",
        "FUSIONKIT_CONNECT",
        "FUSIONKIT_MULTICAST",
        "FUSIONKIT_PREFIX",
        "FUSIONKIT_INSTANCE",
        "FUSIONKIT_LOG_LEVEL",
        "FUSIONKIT_LOG_FORMAT",
        "FUSIONKIT_SOURCE",
        "FUSIONKIT_SENSOR_ID",
        "FUSIONKIT_RECORDING",
        "FUSIONKIT_MODELS_DIR",
        "FUSIONKIT_MODEL",
        "FUSIONKIT_SENSOR_FILTER",
        "FUSIONKIT_STATE_DIR",
    }
)
#: Variables only compose reads (interpolated into the files), documented in docs/deployment.md.
DEPLOY_ENV = frozenset({"FUSIONKIT_HUB", "FUSIONKIT_NODE_IP"})

SEED_PORT = 7447
IMAGE = "fusionkit-mesh:latest"
DOCKERFILE = "deploy/Dockerfile"
CONFIG_IN_CONTAINER = "/etc/fusionkit/zenoh.json5"
DEPLOYMENT_DOC = ROOT / "docs" / "deployment.md"

_INTERPOLATION_RE = re.compile(r"\$\{(FUSIONKIT_[A-Z0-9_]+)")
_MODULE_RE = re.compile(r"^fusionkit_services\.([a-z_][a-z0-9_]*)$")


@dataclass(frozen=True)
class ComposeFile:
    """A compose file and the directory its relative paths are resolved against."""

    path: Path
    base: Path  # the project directory: the first file's directory (overlays use the base's)
    overlay_of: Path | None = None  # the file this one is layered on

    @property
    def name(self) -> str:
        return str(self.path.relative_to(ROOT))


SINGLE_HOST = ComposeFile(ROOT / "docker-compose.yml", ROOT)
HUB = ComposeFile(ROOT / "deploy" / "compose.hub.yml", ROOT, overlay_of=SINGLE_HOST.path)
CAPTURE_NODE = ComposeFile(ROOT / "deploy" / "compose.capture-node.yml", ROOT / "deploy")
COMPOSE_FILES = (SINGLE_HOST, HUB, CAPTURE_NODE)
#: Files that define complete services (the hub file only adjusts docker-compose.yml's).
COMPLETE_FILES = (SINGLE_HOST, CAPTURE_NODE)

#: Environment of a camera PC for the capture-node file (TEST-NET addresses, RFC 5737).
NODE_ENV = {
    "FUSIONKIT_HUB": "192.0.2.10",
    "FUSIONKIT_NODE_IP": "192.0.2.21",
    "FUSIONKIT_SENSOR_ID": "kinect-1",
}
#: The message each required variable of the capture-node file is refused with.
NODE_MESSAGES = {
    "FUSIONKIT_HUB": "set FUSIONKIT_HUB to the hub machine's IP",
    "FUSIONKIT_NODE_IP": "set FUSIONKIT_NODE_IP",
    "FUSIONKIT_SENSOR_ID": "set FUSIONKIT_SENSOR_ID",
}


#: What compose substitutes in the pure-Python checks: a camera PC's and the hub's variables.
DEPLOY_VALUES = {**NODE_ENV}

_VAR_RE = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}")


def interpolate(text: str, values: dict[str, str]) -> str:
    """Compose's ${VAR}, ${VAR:-default}, ${VAR-default}, ${VAR:?message}, ${VAR?message}."""

    def one(m: re.Match) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3)
        value = values.get(name)
        missing = value is None or (value == "" and op is not None and op.startswith(":"))
        if op and op.endswith("?") and missing:
            raise AssertionError(f"{name} is required: {arg}")
        if op and op.endswith("-") and missing:
            return arg
        return value or ""

    return _VAR_RE.sub(one, text).replace("$$", "$")


# -- (b) helpers: read the files as YAML ------------------------------------------------------


def _yaml():
    return pytest.importorskip(
        "yaml", reason="PyYAML is not installed: it is needed in the dev extra (pyyaml>=6)"
    )


def load(compose: ComposeFile) -> dict:
    doc = _yaml().safe_load(compose.path.read_text())  # safe_load resolves the `<<` merge keys
    assert isinstance(doc, dict) and isinstance(doc.get("services"), dict), (
        f"{compose.name}: expected a top-level mapping with `services`"
    )
    return doc


def environment(service: dict) -> dict[str, str | None]:
    """A service's `environment` as a mapping (None = passed through from the shell)."""
    env = service.get("environment") or {}
    if isinstance(env, list):
        pairs = (item.partition("=") for item in env)
        return {k: (v if sep else None) for k, sep, v in pairs}
    return {k: (None if v is None else str(v)) for k, v in env.items()}


def substituted(service: dict, values: dict[str, str]) -> dict:
    """`service` with its environment and command interpolated as compose would."""
    env = environment(service)
    return {
        **service,
        "environment": {k: v if v is None else interpolate(v, values) for k, v in env.items()},
        "command": [interpolate(str(a), values) for a in service.get("command") or []],
    }


def complete_services() -> Iterator[tuple[ComposeFile, str, dict]]:
    """Every service of the files that define whole services, variables substituted."""
    for compose in COMPLETE_FILES:
        for name, service in load(compose)["services"].items():
            yield compose, name, substituted(service, DEPLOY_VALUES)


def merged_hub_services() -> dict[str, dict]:
    """docker-compose.yml with deploy/compose.hub.yml on top (environment merged key by key)."""
    base = load(SINGLE_HOST)["services"]
    merged = {}
    for name, over in load(HUB)["services"].items():
        assert name in base, f"{HUB.name}: service {name!r} is not in docker-compose.yml"
        service = {**base[name], **over}
        service["environment"] = {**environment(base[name]), **environment(over)}
        merged[name] = substituted(service, DEPLOY_VALUES)
    return merged


def flag_values(command: list[str], flag: str) -> list[str]:
    return [command[i + 1] for i, arg in enumerate(command[:-1]) if arg == flag]


def endpoints(service: dict, kind: str) -> list[str]:
    """The listen or connect endpoints a service is given (flags, else environment)."""
    command = [str(a) for a in service.get("command") or []]
    given = flag_values(command, f"--{kind}")
    if given:
        return given
    value = environment(service).get(f"FUSIONKIT_{kind.upper()}")
    return [ep.strip() for ep in (value or "").split(",") if ep.strip()]


def port_of(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1].split("#")[0].split("?")[0])


def host_of(endpoint: str) -> str:
    return endpoint.split("/", 1)[1].rsplit(":", 1)[0]


def bind_mounts(compose: ComposeFile, service: dict) -> Iterator[tuple[Path, str]]:
    """(host path, container path) of each bind mount (named volumes are skipped)."""
    for volume in service.get("volumes") or []:
        if isinstance(volume, dict):
            if volume.get("type") != "bind":
                continue
            source, target = volume["source"], volume["target"]
        else:
            source, _, rest = str(volume).partition(":")
            target = rest.split(":", 1)[0]
            if not source.startswith((".", "/", "~")):
                continue  # a named volume
        yield (compose.base / source).resolve(), target


def mounted_zenoh_config(compose: ComposeFile, service: dict) -> Path | None:
    """The host file mounted where FUSIONKIT_ZENOH_CONFIG points, if any."""
    in_container = environment(service).get("FUSIONKIT_ZENOH_CONFIG")
    for host, target in bind_mounts(compose, service):
        if target == in_container:
            return host
    return None


def resolved_zenoh_config(compose: ComposeFile, service: dict):
    """The zenoh.Config the service's own option parsing builds from its compose settings."""
    from fusionkit.mesh.config import common_options, mesh_settings
    from fusionkit.mesh.session import zenoh_config

    env = {k: v for k, v in environment(service).items() if v is not None}
    host_config = mounted_zenoh_config(compose, service)
    if host_config is not None:
        env["FUSIONKIT_ZENOH_CONFIG"] = str(host_config)
    command = [str(a) for a in service.get("command") or []]
    args = argparse.Namespace(
        listen=flag_values(command, "--listen") or None,
        connect=flag_values(command, "--connect") or None,
        multicast=False if "--no-multicast" in command else None,
    )
    return zenoh_config(mesh_settings(common_options(args, env=env)))


# -- (b) the checks -------------------------------------------------------------------------


def service_module(command: list[str]) -> str:
    """The service module a command runs: ``python -m MODULE ...``, or under the supervisor,
    ``fusionkit supervise [--name N] [--no-spare] MODULE ...`` (parsed by its own parser)."""
    if command[:2] == ["python", "-m"]:
        return command[2]
    assert command[:2] == ["fusionkit", "supervise"], command
    from fusionkit.cli import build_parser

    return build_parser().parse_args(command[1:]).module


def test_every_command_runs_an_existing_service_module():
    seen = set()
    for compose, name, service in complete_services():
        command = service.get("command")
        assert isinstance(command, list) and len(command) >= 3, (
            f"{compose.name}: {name}: command must be a list "
            f'["python", "-m", "fusionkit_services.<module>", ...], got {command!r}'
        )
        assert command[:2] in (["python", "-m"], ["fusionkit", "supervise"]), (
            f"{compose.name}: {name}: {command!r}"
        )
        module = service_module(command)
        match = _MODULE_RE.match(module)
        assert match, f"{compose.name}: {name}: {module!r} is not fusionkit_services.<module>"
        main = ROOT / "services" / match.group(1) / "__main__.py"
        assert main.is_file(), (
            f"{compose.name}: service {name} runs {module}, but {main.relative_to(ROOT)} "
            "does not exist"
        )
        seen.add(match.group(1))
    assert {"mesh_clock", "kinect_capture", "error_predict", "registrar", "fuser"} <= seen


def test_mesh_clock_is_the_one_clock_host_and_the_fuser_polls_it():
    """A fuser hosts the mesh clock unless told not to; next to mesh-clock (the seed, which
    must not restart with the fuser) that would make two clock hosts."""
    services = load(SINGLE_HOST)["services"]
    assert "--no-clock" in services["fuser"]["command"]
    assert services["mesh-clock"]["command"][2] == "fusionkit_services.mesh_clock"
    assert "fuser" in merged_hub_services()
    from fusionkit.supervisor import embedded_default

    procs = {p.name: p for p in embedded_default()}
    assert "--no-clock" in procs["fuser"].args and "mesh-clock" in procs


def test_the_registrar_keeps_its_state_in_a_named_volume_the_service_user_owns():
    """FUSIONKIT_STATE_DIR is a named volume (declared at the top level) at the service user's
    home in the image, so docker initialises the volume owned by that user."""
    doc = load(SINGLE_HOST)
    registrar = doc["services"]["registrar"]
    state_dir = environment(registrar).get("FUSIONKIT_STATE_DIR")
    assert state_dir == "/var/lib/fusionkit"
    named = {}
    for volume in registrar.get("volumes") or []:
        source, _, rest = str(volume).partition(":")
        if not source.startswith((".", "/", "~")):
            named[source] = rest.split(":", 1)[0]
    assert named == {"registrar-state": state_dir}, registrar.get("volumes")
    assert "registrar-state" in (doc.get("volumes") or {}), "declare the volume at the top level"
    # overriding `volumes` drops the anchor's: the Zenoh config must be mounted again
    assert mounted_zenoh_config(SINGLE_HOST, registrar) is not None
    useradd = next(a for w, a in dockerfile_instructions() if w == "RUN" and "useradd" in a)
    assert f"--home-dir {state_dir}" in useradd and "--create-home" in useradd


def test_the_single_host_mesh_tracks_markers_beside_the_rig():
    """The simulated rig renders its images (the rendering nicer than its body frames) and
    marker-extract reads them; the fuser keeps its rigid-body definitions in a named volume."""
    services = load(SINGLE_HOST)["services"]
    capture = services["kinect-capture"]["command"]
    assert "--images" in capture and capture[capture.index("--worker-nice") + 1] == "5"
    extract = services["marker-extract"]["command"]
    assert extract[2] == "fusionkit_services.marker_extract" and "--worker-nice" in extract
    fuser = services["fuser"]
    assert environment(fuser).get("FUSIONKIT_STATE_DIR") == "/var/lib/fusionkit"
    assert "fuser-state:/var/lib/fusionkit" in fuser["volumes"]
    assert mounted_zenoh_config(SINGLE_HOST, fuser) is not None
    # error-predict keeps the model of its last accepted swap across a container's restart
    predict = services["error-predict"]
    assert environment(predict).get("FUSIONKIT_STATE_DIR") == "/var/lib/fusionkit"
    assert "error-predict-state:/var/lib/fusionkit" in predict["volumes"]
    assert mounted_zenoh_config(SINGLE_HOST, predict) is not None
    assert "marker-extract" in merged_hub_services()


def test_the_exporter_is_reachable_from_the_host_only():
    """In its container the exporter listens on every interface (the container's loopback is
    unreachable through a mapping); the host publishes its ports on its own loopback only, the
    compatible ones on the original FusionKit's 81 / 82. On the hub (host networking) it binds
    the hub's loopback."""
    exporter = load(SINGLE_HOST)["services"]["exporter"]
    assert flag_values(exporter["command"], "--bind") == ["0.0.0.0"]
    assert set(exporter["ports"]) == {
        "127.0.0.1:81:8081",
        "127.0.0.1:82:8082",
        "127.0.0.1:8083:8083",
    }
    hub = merged_hub_services()["exporter"]
    assert flag_values(hub["command"], "--bind") == ["127.0.0.1"]


def test_overlay_services_exist_in_the_base_file():
    base = load(SINGLE_HOST)["services"]
    extra = sorted(set(load(HUB)["services"]) - set(base))
    assert not extra, f"{HUB.name} adjusts services docker-compose.yml does not define: {extra}"


def test_mounted_paths_and_build_files_exist():
    for compose in COMPOSE_FILES:
        for name, service in load(compose)["services"].items():
            for host, _ in bind_mounts(compose, service):
                assert host.exists(), f"{compose.name}: {name} mounts {host}, which does not exist"
            build = service.get("build")
            if build is None:
                continue
            context = (compose.base / build["context"]).resolve()
            dockerfile = context / build.get("dockerfile", "Dockerfile")
            assert context == ROOT, f"{compose.name}: {name}: build context {context} != {ROOT}"
            assert dockerfile.is_file(), f"{compose.name}: {name}: no Dockerfile {dockerfile}"


def test_every_fusionkit_variable_is_documented():
    doc = DEPLOYMENT_DOC.read_text()
    for compose in COMPOSE_FILES:
        for name, service in load(compose)["services"].items():
            for var in environment(service):
                if var.startswith("FUSIONKIT_"):
                    assert var in SERVICE_ENV, (
                        f"{compose.name}: {name} sets {var}, which no service reads "
                        f"(documented: {', '.join(sorted(SERVICE_ENV))})"
                    )
        for var in set(_INTERPOLATION_RE.findall(compose.path.read_text())):
            assert var in SERVICE_ENV | DEPLOY_ENV, f"{compose.name} interpolates unknown {var}"
            assert var in doc, f"{compose.name} uses {var}; docs/deployment.md does not explain it"


def test_every_service_runs_under_init_from_the_one_image():
    for compose, name, service in complete_services():
        where = f"{compose.name}: {name}"
        assert service.get("init") is True, f"{where}: needs `init: true` (SIGTERM to Python)"
        assert service.get("stop_grace_period"), f"{where}: needs a stop_grace_period"
        assert service.get("restart") == "unless-stopped", f"{where}: restart: unless-stopped"
        assert service.get("image") == IMAGE, f"{where}: image must be {IMAGE}"
        assert service.get("build", {}).get("dockerfile") == DOCKERFILE, f"{where}: build"
        assert "entrypoint" not in service, f"{where}: the image has no entrypoint to override"


def test_every_service_has_explicit_endpoints_and_multicast_off():
    for compose, name, service in complete_services():
        where = f"{compose.name}: {name}"
        command = [str(a) for a in service.get("command") or []]
        multicast = environment(service).get("FUSIONKIT_MULTICAST")
        assert multicast in ("0", "false") or "--no-multicast" in command, (
            f"{where}: multicast scouting must be off (FUSIONKIT_MULTICAST=0 or --no-multicast)"
        )
        config = mounted_zenoh_config(compose, service)
        assert config is not None, f"{where}: FUSIONKIT_ZENOH_CONFIG must name a mounted file"
        listen, connect = endpoints(service, "listen"), endpoints(service, "connect")
        is_seed = not connect
        if is_seed:
            assert [port_of(ep) for ep in listen] == [SEED_PORT], (
                f"{where}: connects to nobody, so it is the seed and must listen on port "
                f"{SEED_PORT} explicitly; listens on {listen}"
            )
        else:
            assert all(port_of(ep) == SEED_PORT for ep in connect), f"{where}: {connect}"


def test_single_host_mesh_has_one_seed_everyone_connects_to():
    services = load(SINGLE_HOST)["services"]
    seeds = [n for n, s in services.items() if not endpoints(s, "connect")]
    assert seeds == ["mesh-clock"]
    for name, service in services.items():
        if name != "mesh-clock":
            assert endpoints(service, "connect") == [f"tcp/mesh-clock:{SEED_PORT}"], name


def test_container_environment_resolves_to_the_intended_zenoh_config():
    """What a service in a container will really use: file, then env, through its own parser."""
    hub = [(HUB, name, service) for name, service in merged_hub_services().items()]
    for compose, name, service in [*complete_services(), *hub]:
        where = f"{compose.name}: {name}"
        cfg = resolved_zenoh_config(compose, service)
        assert cfg.get_json("mode") == '"peer"', where
        assert cfg.get_json("scouting/multicast/enabled") == "false", where
        assert cfg.get_json("scouting/gossip/enabled") == "true", where
        assert cfg.get_json("scouting/gossip/multihop") == "true", where  # partitions heal
        assert cfg.get_json("transport/shared_memory/enabled") == "false", where
        listen = endpoints(service, "listen") or ["tcp/0.0.0.0:7447"]
        assert cfg.get_json("listen/endpoints") == _json_list(listen), where
        assert cfg.get_json("connect/endpoints") == _json_list(endpoints(service, "connect"))


def _json_list(items: list[str]) -> str:
    import json

    return json.dumps(items, separators=(",", ":"))


def test_scaled_capture_node_has_no_fixed_identity():
    """Replicas of kinect-capture-node must differ: nothing may pin a name, port or id."""
    node = load(SINGLE_HOST)["services"]["kinect-capture-node"]
    assert node.get("profiles") == ["per-sensor"]
    for key in ("container_name", "hostname", "ports"):
        assert key not in node, f"kinect-capture-node: {key} would make replicas clash"
    env = environment(node)
    for var in ("FUSIONKIT_SENSOR_ID", "FUSIONKIT_INSTANCE"):
        assert env.get(var) is None, f"{var} must only pass through from the shell (bare key)"


def test_hub_overlay_uses_host_networking_with_distinct_reachable_listeners():
    text = HUB.path.read_text()
    assert "${FUSIONKIT_HUB:?" in text, "FUSIONKIT_HUB must be required (${FUSIONKIT_HUB:?...})"
    hub = DEPLOY_VALUES["FUSIONKIT_HUB"]
    ports: dict[int, str] = {}
    for name, service in merged_hub_services().items():
        assert service.get("network_mode") == "host", f"{HUB.name}: {name}: network_mode host"
        for ep in endpoints(service, "listen"):
            assert host_of(ep) not in ("0.0.0.0", "[::]"), (
                f"{HUB.name}: {name} listens on {ep}: a wildcard advertises addresses the "
                "camera PCs cannot reach"
            )
            port = port_of(ep)
            if port:
                assert port not in ports, f"{name} and {ports[port]} both listen on {port}"
                ports[port] = name
            assert host_of(ep) == hub, f"{HUB.name}: {name} listens on {ep}, not on {hub}"
        if name != "mesh-clock":
            assert endpoints(service, "connect") == [f"tcp/{hub}:{SEED_PORT}"], name
    assert ports.get(SEED_PORT) == "mesh-clock"


def test_capture_node_requires_hub_address_and_sensor_id():
    text = CAPTURE_NODE.path.read_text()
    for var in NODE_MESSAGES:
        assert "${" + var + ":?" in text, f"{CAPTURE_NODE.name}: {var} must be required"
    (service,) = load(CAPTURE_NODE)["services"].values()
    assert service.get("network_mode") == "host"
    command = [str(a) for a in service["command"]]
    assert flag_values(command, "--source") == ["kinect"]


# -- (b) the image ----------------------------------------------------------------------------


def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of deploy/Dockerfile, continuation lines joined."""
    text = (ROOT / DOCKERFILE).read_text()
    joined = re.sub(
        r"\\\n", " ", "\n".join(ln for ln in text.splitlines() if not ln.startswith("#"))
    )
    out = []
    for line in joined.splitlines():
        if line.strip():
            word, _, rest = line.strip().partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def test_dockerfile_builds_one_unprivileged_image_without_entrypoint():
    steps = dockerfile_instructions()
    words = [w for w, _ in steps]
    assert steps[0] == ("FROM", "python:3.11-slim")
    assert any(w == "RUN" and "pip install --no-cache-dir ." in a for w, a in steps)
    assert "ENTRYPOINT" not in words, "compose's command must be the whole command line"
    assert "CMD" in words and "LABEL" in words
    users = [a for w, a in steps if w == "USER"]
    assert users and users[-1] not in ("root", "0"), "the services must not run as root"
    assert words.index("USER") > max(i for i, w in enumerate(words) if w == "RUN"), (
        "USER must come after the last RUN (installs need root)"
    )


def dockerignore_patterns() -> list[str]:
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    return [ln.strip() for ln in lines if ln.strip() and not ln.startswith("#")]


def _docker_pattern(pattern: str) -> re.Pattern:
    """Docker's .dockerignore match (Go filepath.Match plus `**`) as a regex."""
    pattern = pattern.strip("/")
    out, i = "", 0
    while i < len(pattern):
        if pattern.startswith("**/", i):
            out, i = out + "(?:.*/)?", i + 3
        elif pattern.startswith("**", i):
            out, i = out + ".*", i + 2
        elif pattern[i] == "*":
            out, i = out + "[^/]*", i + 1
        elif pattern[i] == "?":
            out, i = out + "[^/]", i + 1
        else:
            out, i = out + re.escape(pattern[i]), i + 1
    return re.compile(out + r"\Z")


def ignored(path: str, patterns: list[str]) -> bool:
    """Whether `path` (relative, '/'-separated) is left out of the build context."""
    regexes = [_docker_pattern(p) for p in patterns if not p.startswith("!")]
    parts = path.split("/")
    prefixes = ["/".join(parts[: k + 1]) for k in range(len(parts))]
    return any(r.match(p) for r in regexes for p in prefixes)


def test_dockerignore_leaves_out_local_state_but_not_the_project():
    patterns = dockerignore_patterns()
    for path in (
        ".venv/bin/python",
        ".git/HEAD",
        "out/sim-report.json",
        "shared/fusionkit/__pycache__/cli.cpython-311.pyc",
        "run.jsonl.gz",
        "out/run.jsonl.gz",
        "shared/fusionkit_mesh.egg-info/PKG-INFO",
    ):
        assert ignored(path, patterns), f"{path} should not be in the build context"
    for path in (
        "pyproject.toml",
        "README.md",
        "shared/fusionkit/__init__.py",
        "shared/fusionkit/data/cmu_01_01_kinect25.npz",
        "services/mesh_clock/__main__.py",
        "deploy/zenoh/peer.json5",
    ):
        assert not ignored(path, patterns), f"{path} is needed in the build context"


@pytest.mark.slow
def test_build_context_installs_every_service(tmp_path):
    """`pip install .` of the Dockerfile, run on exactly the files the build context holds."""
    patterns = dockerignore_patterns()
    context = tmp_path / "context"
    for top, dirs, files in os.walk(ROOT):
        here = Path(top).relative_to(ROOT)
        dirs[:] = [d for d in dirs if not ignored((here / d).as_posix(), patterns)]
        for name in files:
            rel = (here / name).as_posix()
            if not ignored(rel, patterns):
                (context / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(ROOT / rel, context / rel)
    wheels = tmp_path / "wheels"
    run = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(context)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, f"pip wheel failed on the build context:\n{run.stderr[-3000:]}"
    (wheel,) = wheels.glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for module in ("mesh_clock", "kinect_capture", "error_predict", "registrar"):
        assert f"fusionkit_services/{module}/__main__.py" in names
    assert "fusionkit/registration/registrar.py" in names
    assert any(n.startswith("fusionkit/data/") for n in names)


# -- (b) the Zenoh files ----------------------------------------------------------------------


def test_zenoh_files_load_and_set_what_the_mesh_needs():
    import zenoh

    peer = zenoh.Config.from_file(str(ROOT / "deploy/zenoh/peer.json5"))
    assert peer.get_json("mode") == '"peer"'
    assert peer.get_json("listen/endpoints") == '["tcp/0.0.0.0:7447"]'
    assert peer.get_json("connect/endpoints") == "[]"  # the seed can use this file as it is
    assert peer.get_json("scouting/multicast/enabled") == "false"
    assert peer.get_json("scouting/gossip/enabled") == "true"
    assert peer.get_json("scouting/gossip/multihop") == "true"
    capture = zenoh.Config.from_file(str(ROOT / "deploy/zenoh/capture-host.json5"))
    assert capture.get_json("scouting/gossip/multihop") == "true"
    assert peer.get_json("transport/shared_memory/enabled") == "false"
    router = zenoh.Config.from_file(str(ROOT / "deploy/zenoh/router.json5"))
    assert router.get_json("mode") == '"router"'
    assert router.get_json("scouting/multicast/enabled") == "false"
    assert router.get_json("scouting/gossip/enabled") == "true"
    assert router.get_json("routing/router/peers_failover_brokering") == "true"


# -- (a) docker-compose -----------------------------------------------------------------------

needs_compose = pytest.mark.skipif(
    shutil.which("docker-compose") is None,
    reason="docker-compose is not installed (Debian package docker-compose; .ci/run installs it)",
)


def compose(*args: str, **env: str) -> subprocess.CompletedProcess:
    """Run docker-compose in the repository root with no FUSIONKIT_*/COMPOSE_* from outside."""
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("FUSIONKIT_", "COMPOSE_"))}
    return subprocess.run(
        ["docker-compose", *args],
        cwd=ROOT,
        env={**clean, **env},
        capture_output=True,
        text=True,
        timeout=120,
    )


def ok(run: subprocess.CompletedProcess) -> str:
    assert run.returncode == 0, f"{' '.join(run.args)} failed:\n{run.stderr}"
    return run.stdout


@needs_compose
def test_compose_validates_the_single_host_mesh():
    out = ok(compose("-f", "docker-compose.yml", "config"))
    assert "tcp/mesh-clock:7447" in out
    mounts = re.findall(r"- (/\S+):/etc/fusionkit/zenoh\.json5:ro", out)
    assert mounts and all(Path(m).is_file() for m in mounts), out
    services = ok(compose("-f", "docker-compose.yml", "config", "--services")).split()
    assert sorted(services) == [
        "error-predict",
        "exporter",
        "fuser",
        "fuser-standby",
        "kinect-capture",
        "kinect-capture-node",
        "marker-extract",
        "mesh-clock",
        "registrar",
    ]
    profiles = ok(compose("-f", "docker-compose.yml", "config", "--profiles")).split()
    assert sorted(profiles) == ["per-sensor", "standby"]
    assert sorted(ok(compose("-f", "docker-compose.yml", "config", "--volumes")).split()) == [
        "error-predict-state",
        "exporter-captures",
        "fuser-standby-state",
        "fuser-state",
        "registrar-state",
    ]
    ok(compose("-f", "docker-compose.yml", "--profile", "per-sensor", "config", "-q"))
    # the standby fuser: the fuser's command as another instance, its own state volume
    out = ok(compose("-f", "docker-compose.yml", "--profile", "standby", "config"))
    assert "--instance" in out and "standby" in out and "fuser-standby-state" in out


@needs_compose
def test_compose_validates_the_hub_overlay_and_requires_the_hub_address():
    files = ("-f", "docker-compose.yml", "-f", "deploy/compose.hub.yml")
    out = ok(compose(*files, "config", FUSIONKIT_HUB="192.0.2.10"))
    assert "FUSIONKIT_LISTEN: tcp/192.0.2.10:7447" in out
    assert out.count("network_mode: host") == 9, out
    assert "FUSIONKIT_LISTEN: tcp/192.0.2.10:7450" in out  # the registrar's port
    assert "FUSIONKIT_LISTEN: tcp/192.0.2.10:7451" in out  # the fuser's
    assert "FUSIONKIT_LISTEN: tcp/192.0.2.10:7452" in out  # the exporter's
    assert "FUSIONKIT_LISTEN: tcp/192.0.2.10:7453" in out  # marker-extract's (hub-sim)
    assert "FUSIONKIT_LISTEN: tcp/192.0.2.10:7454" in out  # the standby fuser's
    missing = compose(*files, "config")
    assert missing.returncode != 0
    assert "set FUSIONKIT_HUB" in missing.stderr, missing.stderr


@needs_compose
def test_compose_validates_a_camera_pc():
    out = ok(compose("-f", "deploy/compose.capture-node.yml", "config", **NODE_ENV))
    assert "FUSIONKIT_CONNECT: tcp/192.0.2.10:7447" in out
    assert "FUSIONKIT_LISTEN: tcp/192.0.2.21:7447" in out
    assert "FUSIONKIT_SENSOR_ID: kinect-1" in out
    mounts = re.findall(r"- (/\S+):/etc/fusionkit/zenoh\.json5:ro", out)
    assert mounts and all(Path(m).is_file() for m in mounts), out


@needs_compose
@pytest.mark.parametrize("var", sorted(NODE_MESSAGES))
@pytest.mark.parametrize("value", [None, ""], ids=["unset", "empty"])
def test_compose_refuses_a_camera_pc_without_a_required_variable(var, value):
    env = {k: v for k, v in NODE_ENV.items() if k != var}
    if value is not None:
        env[var] = value
    run = compose("-f", "deploy/compose.capture-node.yml", "config", **env)
    assert run.returncode != 0, f"accepted without {var}:\n{run.stdout}"
    assert NODE_MESSAGES[var] in run.stderr, run.stderr
