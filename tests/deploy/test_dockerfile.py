"""The Dockerfile is hadolint-clean and has the structure deploy/README.md promises.

The image itself is built and run in test_container.py; this is lint and structure.
"""
import re
import subprocess

from harness.paths import DEPLOY, ROOT

from harness.deploy import tool

DOCKERFILE = DEPLOY / "Dockerfile"


def stages():
    """{stage name: [instruction lines]} with continuation lines joined."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out, cur = {}, None
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = re.match(r"FROM\s+(\S+)(?:\s+AS\s+(\S+))?", line, re.I)
        if m:
            cur = m.group(2) or f"_final_from_{m.group(1)}"
            out[cur] = [line]
        elif cur:
            out[cur].append(line)
    return out


def test_hadolint_clean():
    out = subprocess.run([tool("hadolint"), "--no-color", str(DOCKERFILE)], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    # Every inline ignore carries a reason next to it.
    lines = DOCKERFILE.read_text().splitlines()
    for i, line in enumerate(lines):
        if "hadolint ignore" in line:
            near = "\n".join(lines[max(0, i - 3): i + 8])
            assert re.search(r"\(DL\d+,", near), f"ignore without a reason near line {i + 1}"


def test_multi_stage_with_cargo_chef_caching():
    s = stages()
    for name in ("chef", "planner", "builder", "runtime-base", "runtime", "dist", "prebuilt", "gpu", "model"):
        assert name in s, f"stage {name} missing"
    builder = s["builder"]
    cook = next(i for i, l in enumerate(builder) if "cargo chef cook" in l)
    copy_all = next(i for i, l in enumerate(builder) if l.startswith("COPY . ."))
    build = next(i for i, l in enumerate(builder) if "cargo build --release" in l)
    assert cook < copy_all < build, "dependencies must be cooked before the sources are copied"
    assert any("recipe.json" in l and "--from=planner" in l for l in builder)
    assert "-p evadrive-server" in builder[build]


def test_runtime_is_slim_non_root_with_healthcheck_and_env_config():
    s = stages()
    rt = s["runtime-base"]
    assert re.match(r"FROM debian:\$\{DEBIAN_RELEASE\}-slim", rt[0]) and "ARG DEBIAN_RELEASE=bookworm" in DOCKERFILE.read_text()
    users = [l.split()[1] for l in rt if l.startswith("USER ")]
    assert users and re.fullmatch(r"[1-9]\d*:[1-9]\d*", users[-1]), users
    assert any(l.startswith("EXPOSE") and "50051" in l and "9090" in l for l in rt)
    hc = [l for l in rt if l.startswith("HEALTHCHECK")]
    assert hc and '"/usr/local/bin/evadrive-server", "probe"' in hc[0]
    env = " ".join(l for l in rt if l.startswith("ENV"))
    assert "EVADRIVE_ADDR=0.0.0.0:50051" in env and "EVADRIVE_METRICS_ADDR=0.0.0.0:9090" in env
    assert "EVADRIVE_MODEL" not in env, "the embedded model is the default"
    assert any("ENTRYPOINT" in l and "evadrive-server" in l for l in rt)
    # The two ways to get the server: built here, or a prebuilt binary from the `dist` context.
    assert s["runtime"][0] == "FROM runtime-base AS runtime"
    assert any("--from=builder" in l and "/usr/local/bin/evadrive-server" in l for l in s["runtime"])
    assert s["dist"] == ["FROM scratch AS dist"], "an empty stage that --build-context dist=... replaces"
    assert s["prebuilt"][0] == "FROM runtime-base AS prebuilt"
    assert any("--from=dist" in l and "/usr/local/bin/evadrive-server" in l for l in s["prebuilt"])
    # GPU: Vulkan loader, NVIDIA capabilities, non-root again.
    gpu = s["gpu"]
    assert gpu[0].startswith("FROM runtime")
    assert any("libvulkan1" in l for l in gpu)
    assert any("NVIDIA_DRIVER_CAPABILITIES=compute,graphics,utility" in l for l in gpu)
    gusers = [l.split()[1] for l in gpu if l.startswith("USER ")]
    assert re.fullmatch(r"[1-9]\d*:[1-9]\d*", gusers[-1]), gusers
    # The default target (last stage) is the CPU runtime.
    last = list(s)[-1]
    assert s[last][0] == "FROM runtime", s[last]


def test_dockerignore_keeps_what_the_build_needs():
    rules = [l.strip() for l in (ROOT / ".dockerignore").read_text().splitlines() if l.strip() and not l.startswith("#")]
    for excluded in ("target", ".venv", ".git"):
        assert excluded in rules, excluded
    for needed in ("server", "proto", "models", "Cargo.toml", "Cargo.lock", "models/tiny", "models/demo"):
        assert needed not in rules and f"{needed}/" not in rules, needed
    for copied in re.findall(r"^COPY (?!--from)(?:--\S+ )*(\S+) ", DOCKERFILE.read_text(), re.M):
        if copied not in (".", "${MODEL_DIR}"):
            assert (ROOT / copied).exists(), copied
