"""Run one LIGGGHTS job in a temporary directory with a timeout and reduce its output to a record.

A job is input text plus auxiliary files (meshes); the raw dumps stay in the temporary directory
and are deleted with it, so nothing large ever reaches the repository.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

LIGGGHTS = "liggghts"
_LIVE: set[subprocess.Popen[bytes]] = set()  # running ranks, so a stopped sweep leaves no orphans


def stop_all() -> None:
    """Kill the LIGGGHTS processes this process started (e.g. on SIGTERM)."""
    for proc in list(_LIVE):
        proc.kill()


@dataclass
class JobFiles:
    """What one run needs: the input script and the files it reads (name -> text)."""

    input_text: str
    files: dict[str, str] = field(default_factory=dict)

    def sha256(self) -> str:
        """Hash of the input and every file it reads: the identity of the run's physics."""
        h = hashlib.sha256(self.input_text.encode())
        for name in sorted(self.files):
            h.update(name.encode())
            h.update(self.files[name].encode())
        return h.hexdigest()


@dataclass
class RunResult:
    ok: bool
    wall_s: float
    workdir: Path
    error: str = ""


def liggghts_version(exe: str = LIGGGHTS) -> str:
    """The version banner, e.g. 'LIGGGHTS-PUBLIC 3.8.0'; 'unknown' when the binary is missing."""
    path = shutil.which(exe)
    if path is None:
        return "unknown"
    with tempfile.TemporaryDirectory() as tmp:
        Path(tmp, "in.v").write_text("units si\n")
        try:
            subprocess.run([path, "-in", "in.v", "-log", "log.txt", "-screen", "screen.txt"], cwd=tmp,
                           env=_env(), timeout=30, capture_output=True)
            text = Path(tmp, "screen.txt").read_text(errors="replace")
        except (OSError, subprocess.TimeoutExpired):
            return "unknown"
    m = re.search(r"Version\s+([^,]+)", text)
    return m.group(1).strip() if m else "unknown"


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("OMPI_ALLOW_RUN_AS_ROOT", "1")
    env.setdefault("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def run_liggghts(job: JobFiles, workdir: Path, timeout_s: float, nice: int = 10, exe: str = LIGGGHTS) -> RunResult:
    """One rank, niced; the screen goes to a file (`-screen none` crashes on STL meshes, dem.md)."""
    for name, text in job.files.items():
        (workdir / name).write_text(text)
    (workdir / "in.job").write_text(job.input_text)
    path = shutil.which(exe)
    if path is None:
        return RunResult(False, 0.0, workdir, f"{exe} not found")
    cmd = [path, "-in", "in.job", "-log", "log.txt", "-screen", "screen.txt"]
    if nice and shutil.which("nice"):
        cmd = ["nice", "-n", str(nice), *cmd]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=workdir, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _LIVE.add(proc)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return RunResult(False, time.monotonic() - t0, workdir, f"timeout after {timeout_s:.0f} s")
    finally:
        _LIVE.discard(proc)
    wall = time.monotonic() - t0
    screen = (workdir / "screen.txt").read_text(errors="replace") if (workdir / "screen.txt").exists() else ""
    err = re.search(r"^ERROR.*$", screen, re.M)
    if proc.returncode != 0 or err:
        return RunResult(False, wall, workdir, err.group(0) if err else f"exit {proc.returncode}")
    return RunResult(True, wall, workdir)


def with_job_dir(job: JobFiles, timeout_s: float, reduce: Callable[[Path], dict[str, object]],
                 keep: Path | None = None) -> tuple[RunResult, dict[str, object]]:
    """Run in a fresh temporary directory and reduce it; `keep` copies the directory for debugging."""
    with tempfile.TemporaryDirectory(prefix="pbdem-") as tmp:
        res = run_liggghts(job, Path(tmp), timeout_s)
        out: dict[str, object] = {}
        if res.ok:
            try:
                out = reduce(Path(tmp))
            except (OSError, ValueError, IndexError) as exc:
                res = RunResult(False, res.wall_s, res.workdir, f"reduce failed: {exc}")
        if keep is not None:
            shutil.copytree(tmp, keep, dirs_exist_ok=True)
    return res, out


def read_dump_frames(path: Path) -> list[tuple[int, dict[str, np.ndarray]]]:
    """All frames of a `dump custom` file as (step, column -> array)."""
    frames = []
    lines = path.read_text().splitlines()
    i = 0
    while i < len(lines):
        if lines[i].startswith("ITEM: TIMESTEP"):
            step = int(lines[i + 1])
            n = int(lines[i + 3])
            cols = lines[i + 8].split()[2:]
            rows = lines[i + 9 : i + 9 + n]
            data = np.array([[float(v) for v in r.split()] for r in rows]) if n else np.zeros((0, len(cols)))
            frames.append((step, {c: data[:, k] for k, c in enumerate(cols)}))
            i += 9 + n
        else:
            i += 1
    return frames


def last_frame(path: Path) -> dict[str, np.ndarray]:
    return read_dump_frames(path)[-1][1]


def heap_angle_deg(atoms: dict[str, np.ndarray], bin_m: float = 0.0015, sectors: int = 8) -> float:
    """Angle of the heap's outer flank, the median over azimuthal sectors.

    Per sector the surface is the highest sphere top per radial bin; its slope is fitted outside the
    sector's peak where the surface lies between 20 % and 80 % of the peak height (excludes the
    rounded top and the toe). Sectors make it robust to lopsided or cratered cohesive heaps.
    """
    r = np.hypot(atoms["x"], atoms["y"])
    phi = np.arctan2(atoms["y"], atoms["x"])
    sec = np.minimum(((phi + np.pi) / (2 * np.pi) * sectors).astype(int), sectors - 1)
    top = atoms["z"] + atoms["radius"]
    angles = []
    for k in range(sectors):
        rk, tk = r[sec == k], top[sec == k]
        if len(rk) < 10:
            continue
        idx = (rk / bin_m).astype(int)
        c = np.unique(idx)
        h = np.array([tk[idx == i].max() for i in c])
        c = (c + 0.5) * bin_m
        peak = int(np.argmax(h))
        sel = (np.arange(len(h)) > peak) & (h > 0.2 * h[peak]) & (h < 0.8 * h[peak])
        if sel.sum() >= 3:
            angles.append(float(np.degrees(np.arctan(-np.polyfit(c[sel], h[sel], 1)[0]))))
    if len(angles) < sectors // 2:
        raise ValueError("heap too flat or too small to fit a slope")
    return float(np.median(angles))


def packing_fraction(atoms: dict[str, np.ndarray], radius_m: float, z_top_m: float) -> float:
    """Solid fraction of spheres whose centre lies in a cylinder r < radius_m, 0 < z < z_top_m."""
    r = np.hypot(atoms["x"], atoms["y"])
    m = (r < radius_m) & (atoms["z"] < z_top_m)
    vol = 4.0 / 3.0 * np.pi * atoms["radius"][m] ** 3
    return float(vol.sum() / (np.pi * radius_m**2 * z_top_m))
