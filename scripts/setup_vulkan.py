#!/usr/bin/env python3
"""Install a software Vulkan driver (Mesa lavapipe) into the project, if the machine needs one.

SAPIEN (ManiSkill's renderer) needs a Vulkan device even for state observations. Where the
machine has no Vulkan driver, this script takes Mesa's lavapipe from Debian's own package
archive, unpacks it into ``.vulkan/`` (ignored by git) and writes an ICD json there. Nothing
system-wide changes: apt runs against a private state directory, and dpkg is only read.

Debian 12 ships Mesa 22, whose lavapipe SAPIEN rejects (no ``descriptorBindingPartiallyBound``),
so there the package comes from the ``<codename>-backports`` suite of the mirror already named in
the machine's apt sources. On Debian 13 and later the stock package is new enough.

Standard library only: it runs before the virtual environment exists.

Usage: ``python3 scripts/setup_vulkan.py [--dest .vulkan] [--force]``
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MIN_MESA_MAJOR = 25  # first lavapipe with everything SAPIEN asks for, measured on Debian 12
SYSTEM_ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d")


def log(msg: str) -> None:
    print(f"[setup_vulkan] {msg}", flush=True)


def system_vulkan_ok() -> bool:
    """True when the machine already has a usable Vulkan driver (a GPU ICD, or a new enough lavapipe)."""
    icds = [p for d in SYSTEM_ICD_DIRS for p in glob.glob(os.path.join(d, "*.json"))]
    has_loader = any(glob.glob(p) for p in ("/usr/lib/*/libvulkan.so.1", "/usr/lib/libvulkan.so.1", "/usr/lib64/libvulkan.so.1"))
    if not icds or not has_loader:
        return False
    if any("lvp" not in os.path.basename(p) for p in icds):
        return True  # a hardware driver (nvidia, radeon, intel): use it
    mesa = dpkg_version("mesa-vulkan-drivers")
    return mesa is not None and mesa_major(mesa) >= MIN_MESA_MAJOR


def dpkg_version(package: str) -> str | None:
    out = subprocess.run(
        ["dpkg-query", "-W", "-f=${Status} ${Version}", package], capture_output=True, text=True
    )
    if out.returncode != 0 or not out.stdout.startswith("install ok installed"):
        return None
    return out.stdout.split()[-1]


def mesa_major(version: str) -> int:
    match = re.match(r"(?:\d+:)?(\d+)\.", version)
    return int(match.group(1)) if match else 0


def os_release() -> dict[str, str]:
    fields = {}
    for line in Path("/etc/os-release").read_text().splitlines():
        if "=" in line:
            key, value = line.split("=", 1)
            fields[key] = value.strip().strip('"')
    return fields


def debian_sources(codename: str) -> list[tuple[str, str]]:
    """(URI, signed-by keyring) of the machine's Debian archive mirrors that serve ``codename``.

    Reads both the deb822 ``*.sources`` files and one-line ``*.list`` files.
    """
    found: list[tuple[str, str]] = []
    keyring_default = "/usr/share/keyrings/debian-archive-keyring.gpg"
    for path in sorted(glob.glob("/etc/apt/sources.list.d/*.sources")):
        for stanza in Path(path).read_text().split("\n\n"):
            fields: dict[str, str] = {}
            for line in stanza.splitlines():
                if ":" in line and not line.lstrip().startswith("#"):
                    key, value = line.split(":", 1)
                    fields[key.strip().lower()] = value.strip()
            if "deb" in fields.get("types", "").split() and codename in fields.get("suites", "").split():
                for uri in fields.get("uris", "").split():
                    found.append((uri, fields.get("signed-by", keyring_default)))
    for path in ["/etc/apt/sources.list", *sorted(glob.glob("/etc/apt/sources.list.d/*.list"))]:
        if not os.path.exists(path):
            continue
        for line in Path(path).read_text().splitlines():
            match = re.match(r"\s*deb\s+(\[[^\]]*\]\s+)?(\S+)\s+(\S+)\s", line)
            if match and match.group(3) == codename:
                signed = re.search(r"signed-by=(\S+?)[\s\]]", match.group(1) or "")
                found.append((match.group(2), signed.group(1) if signed else keyring_default))
    # the security mirror serves "<codename>-security", so it never matches; keep order, drop repeats
    return list(dict.fromkeys(found))


def apt_opts(state: Path) -> list[str]:
    """apt-get options for a private state: /etc/apt and dpkg's database stay untouched."""
    return [
        f"-o=Dir::State={state / 'state'}",
        "-o=Dir::State::status=/var/lib/dpkg/status",
        f"-o=Dir::Cache={state / 'cache'}",
        f"-o=Dir::Etc::SourceList={state / 'sources.list'}",
        "-o=Dir::Etc::SourceParts=/dev/null",
        "-o=Debug::NoLocking=1",
        "-o=APT::Sandbox::User=root",
    ]


def apt(state: Path, *args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(["apt-get", *apt_opts(state), *args], check=True, text=True, capture_output=True, cwd=cwd)


def install(dest: Path) -> Path:
    release = os_release()
    if release.get("ID") != "debian":
        raise SystemExit(
            f"no Vulkan driver found and this is {release.get('PRETTY_NAME', 'not Debian')}: install "
            "Mesa >= 25 lavapipe (package mesa-vulkan-drivers) or a GPU driver, then rerun"
        )
    codename = release["VERSION_CODENAME"]
    major = int(release.get("VERSION_ID", "0") or 0)
    suite = f"{codename}-backports" if major and major < 13 else codename
    mirrors = debian_sources(codename)
    if not mirrors:
        raise SystemExit(f"no Debian mirror for '{codename}' in /etc/apt/sources*: cannot fetch mesa-vulkan-drivers")
    uri, keyring = mirrors[0]
    log(f"Debian {major} ({codename}): taking mesa-vulkan-drivers from suite '{suite}' of the configured mirror")

    state = dest / "apt"
    for sub in ("state/lists/partial", "cache/archives/partial", "debs"):
        (state / sub).mkdir(parents=True, exist_ok=True)
    lines = [f"deb [signed-by={keyring}] {uri} {s} main\n" for s in dict.fromkeys([codename, suite])]
    (state / "sources.list").write_text("".join(lines))
    log("apt-get update (private state under .vulkan/apt)")
    apt(state, "-q", "update")

    # Which packages would a real install add? Simulate against dpkg's real status, then download those.
    sim = apt(state, "-s", "install", "--no-install-recommends", f"mesa-vulkan-drivers/{suite}", "libvulkan1")
    wanted = re.findall(r"^Inst (\S+) (?:\[\S+\] )?\((\S+)", sim.stdout, flags=re.M)
    if not wanted:
        raise SystemExit(f"apt found nothing to fetch for mesa-vulkan-drivers/{suite}:\n{sim.stdout}")
    log("downloading " + ", ".join(f"{name}={ver}" for name, ver in wanted))
    debs = state / "debs"
    apt(state, "download", *[f"{n}={v}" for n, v in wanted], cwd=debs)
    root = dest / "root"
    tmp_root = dest / "root.partial"
    shutil.rmtree(tmp_root, ignore_errors=True)
    for deb in sorted(debs.glob("*.deb")):
        subprocess.run(["dpkg-deb", "-x", str(deb), str(tmp_root)], check=True)
    shutil.rmtree(root, ignore_errors=True)
    tmp_root.rename(root)

    lvp = sorted(root.glob("usr/lib/*/libvulkan_lvp.so"))
    if not lvp:
        raise SystemExit(f"libvulkan_lvp.so not found in the unpacked packages under {root}")
    icd = {"file_format_version": "1.0.0", "ICD": {"library_path": str(lvp[0]), "api_version": "1.4.305"}}
    write_atomic(dest / "lvp_icd.json", json.dumps(icd, indent=2) + "\n")
    return dest / "lvp_icd.json"


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dest", type=Path, default=ROOT / ".vulkan")
    parser.add_argument("--force", action="store_true", help="reinstall even if already present")
    args = parser.parse_args()
    dest = args.dest.resolve()
    if not args.force and (dest / "lvp_icd.json").exists():
        log(f"software Vulkan driver already installed: {dest / 'lvp_icd.json'}")
        return
    if not args.force and system_vulkan_ok():
        log("the system has a usable Vulkan driver: installing nothing")
        return
    dest.mkdir(parents=True, exist_ok=True)
    icd = install(dest)
    log(f"installed lavapipe; crl sets VK_ICD_FILENAMES={icd} when it creates an env")


if __name__ == "__main__":
    sys.exit(main())
