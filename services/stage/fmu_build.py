"""Build the stage plant FMU (FMI 2.0 co-simulation) from ``stage_fmu/stage.c`` and ``stage.toml``.

``build_fmu`` generates the C header ``stage_params.h`` and ``modelDescription.xml`` from the
parameter file, compiles with gcc and zips ``stage.fmu``. Results are cached under
``$STAGEHIL_CACHE/fmu/<hash>/stage.fmu`` (default ``$XDG_CACHE_HOME/stagehil``, falling back to
``~/.cache/stagehil``), keyed by a hash of the C sources, the generator, the parameters and the
compiler, so an unchanged build costs one hash.
"""

from __future__ import annotations

import datetime
import hashlib
import os
import shutil
import subprocess
import tempfile
import uuid
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from pathlib import Path

from stagehil.axes import AXES
from stagehil.safefile import write_atomic
from stagehil.stage.params import StageParams, default_params_path, load_stage_params, stage_fmu_dir

MODEL_IDENTIFIER = "stage"
CFLAGS = (
    "-std=c99",
    "-O2",
    "-fPIC",
    "-shared",
    "-fvisibility=hidden",
    "-ffp-contract=off",
    "-Wall",
    "-Wextra",
)
DEFAULT_STEP_SIZE = 1e-4

_FORCE_UNITS = ("N", "N", "N.m", "N", "N.m", "N.m")
_POS_UNITS = ("m", "m", "rad", "m", "rad", "rad")
_VEL_UNITS = ("m/s", "m/s", "rad/s", "m/s", "rad/s", "rad/s")
_UNITS = {  # name -> SI base-unit exponents
    "m": {"m": 1},
    "rad": {"rad": 1},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "kg": {"kg": 1},
    "kg.m2": {"kg": 1, "m": 2},
    "Hz": {"s": -1},
    "m/s": {"m": 1, "s": -1},
    "rad/s": {"rad": 1, "s": -1},
    "1/m": {"m": -1},
    "rad/m": {"rad": 1, "m": -1},
    "m/rad": {"m": 1, "rad": -1},
}
AUTHOR = "stagehil"
LICENSE = (
    "stage model: part of the stagehil distribution; FMI 2.0 headers: 2-clause BSD licence of the "
    "Modelica Association (documentation/licenses/fmi2-LICENSE.txt)"
)
# the sources/ of the FMU (FMI 2.0 source FMU: <SourceFiles> lists the compilation units)
SOURCE_UNITS = ("stage.c",)

BOOLEAN_SWITCHES = (
    ("floor_on", "floor vibration on"),
    ("ripple_on", "linear-motor force ripple on"),
    ("cable_on", "cable-slab force on"),
    ("noise_on", "white sensor noise on y"),
)
DEFAULT_SEED = 1


@dataclass(frozen=True)
class FmuVariable:
    """One scalar Real variable of the FMU (value reference = position in the Real table)."""

    name: str
    group: str
    kind: str  # "input" | "output" | "tunable" | "fixed"
    start: float
    unit: str | None
    description: str


def _vector(group: str, kind: str, values, units, desc: str) -> list[FmuVariable]:
    out = []
    for i, v in enumerate(values):
        unit = units[i] if isinstance(units, tuple) else units
        axis = f", axis {AXES[i]}" if len(values) == 6 else ""
        out.append(FmuVariable(f"{group}[{i + 1}]", group, kind, float(v), unit, f"{desc}{axis}"))
    return out


def _ratio_unit(num: str, den: str) -> str | None:
    """Unit of a gain from quantity ``den`` to ``num`` (None = dimensionless)."""
    if num == den:
        return None
    ratios = {("N.m", "N"): "m", ("N", "N.m"): "1/m", ("rad", "m"): "rad/m", ("m", "rad"): "m/rad"}
    return ratios[(num, den)]


def _matrix(group: str, kind: str, rows, desc: str, row_label=None, unit=None) -> list[FmuVariable]:
    """Entries ``group[i,j]``; ``unit(i, j)`` gives each entry's unit (None: dimensionless)."""
    out = []
    for i, row in enumerate(rows):
        for j, v in enumerate(row):
            rl = row_label(i) if row_label else AXES[i]
            u = unit(i, j) if unit else None
            name = f"{group}[{i + 1},{j + 1}]"
            out.append(FmuVariable(name, group, kind, float(v), u, f"{desc} ({rl}, {AXES[j]})"))
    return out


def _scalar(group: str, kind: str, value: float, unit: str | None, desc: str) -> list[FmuVariable]:
    return [FmuVariable(group, group, kind, float(value), unit, desc)]


def fmu_variables(params: StageParams) -> list[FmuVariable]:
    """The FMU's Real variables in value-reference order, start values taken from ``params``."""
    d = params.disturbance
    zero6 = [0.0] * 6
    modes = params.modes
    mode_label = lambda k: f"mode {k + 1}"  # noqa: E731
    floor_label = lambda k: f"sinusoid {k + 1}"  # noqa: E731
    v: list[FmuVariable] = []
    v += _vector("F", "input", zero6, _FORCE_UNITS, "commanded wrench")
    v += _vector("Fd", "input", zero6, _FORCE_UNITS, "external disturbance wrench at the POC")
    v += _vector("y", "output", zero6, _POS_UNITS, "measured position")
    v += _vector("d", "output", zero6, _FORCE_UNITS, "generated disturbance wrench (ground truth)")
    v += _vector("pos", "output", zero6, _POS_UNITS, "true rigid-body position of the POC (ground truth)")
    v += _scalar("dist_scale", "tunable", d.scale, None, "global scale of the generated disturbances")
    v += _scalar("mass", "fixed", params.mass, "kg", "stage mass")
    v += _vector(
        "inertia", "fixed", params.inertia, "kg.m2", "principal inertia about the CoG (Jxx, Jyy, Jzz)"
    )
    v += _vector("cog_offset", "fixed", params.cog_offset, "m", "CoG offset from the POC (body x, y, z)")
    force_ratio = lambda i, j: _ratio_unit(_FORCE_UNITS[i], _FORCE_UNITS[j])  # noqa: E731
    pos_ratio = lambda i, j: _ratio_unit(_POS_UNITS[i], _POS_UNITS[j])  # noqa: E731
    v += _matrix(
        "allocation", "fixed", params.allocation, "applied wrench per commanded wrench", unit=force_ratio
    )
    v += _matrix("sensor", "fixed", params.sensor, "measured pose per true pose", unit=pos_ratio)
    v += _vector("noise_std", "fixed", params.noise_std, _POS_UNITS, "sensor noise standard deviation")
    v += _vector("mode_freq", "fixed", [m.freq_hz for m in modes], "Hz", "flexible mode frequency")
    v += _vector("mode_damping", "fixed", [m.damping for m in modes], None, "flexible mode relative damping")
    v += _matrix(
        "mode_input", "fixed", [m.input for m in modes], "modal participation of the wrench", mode_label
    )
    v += _matrix(
        "mode_output", "fixed", [m.output for m in modes], "modal deflection at the sensors", mode_label
    )
    v += _vector("floor_freq", "fixed", d.floor.freq_hz, "Hz", "floor vibration frequency")
    v += _matrix(
        "floor_amplitude",
        "fixed",
        d.floor.amplitude,
        "floor vibration amplitude",
        floor_label,
        unit=lambda i, j: _FORCE_UNITS[j],
    )
    v += _scalar(
        "ripple_period", "fixed", d.ripple.period_m, "m", "spatial period of the motor ripple along x"
    )
    v += _vector("ripple_sin1", "fixed", d.ripple.sin1, _FORCE_UNITS, "ripple sin(th) amplitude")
    v += _vector("ripple_cos1", "fixed", d.ripple.cos1, _FORCE_UNITS, "ripple cos(th) amplitude")
    v += _vector("ripple_sin2", "fixed", d.ripple.sin2, _FORCE_UNITS, "ripple sin(2 th) amplitude")
    v += _vector("ripple_cos2", "fixed", d.ripple.cos2, _FORCE_UNITS, "ripple cos(2 th) amplitude")
    v += _vector(
        "ripple_profile", "fixed", d.ripple.profile, None, "ripple amplitude profile (xi, xi^2, eta, xi eta)"
    )
    v += _vector("cable_offset", "fixed", d.cable.offset, _FORCE_UNITS, "cable-slab constant wrench")
    v += _vector("cable_linear_x", "fixed", d.cable.linear_x, _FORCE_UNITS, "cable-slab wrench per xi")
    v += _vector(
        "cable_quadratic_x", "fixed", d.cable.quadratic_x, _FORCE_UNITS, "cable-slab wrench per xi^2"
    )
    v += _vector("cable_linear_y", "fixed", d.cable.linear_y, _FORCE_UNITS, "cable-slab wrench per eta")
    v += _scalar("cable_period", "fixed", d.cable.period_m, "m", "cable-carrier link pitch along x")
    v += _vector("cable_periodic", "fixed", d.cable.periodic, _FORCE_UNITS, "cable-slab periodic amplitude")
    v += _vector(
        "cable_periodic_x", "fixed", d.cable.periodic_x, _FORCE_UNITS, "cable-slab periodic amplitude per xi"
    )
    v += _vector("stroke_x", "fixed", params.stroke_x, "m", "stroke along x (min, max)")
    v += _vector("stroke_y", "fixed", params.stroke_y, "m", "stroke along y (min, max)")
    v += _vector("pos0", "fixed", zero6, _POS_UNITS, "initial position of the POC")
    v += _vector("vel0", "fixed", zero6, _VEL_UNITS, "initial velocity of the POC")
    return v


def _c_double(x: float) -> str:
    r = repr(float(x))
    return r if any(ch in r for ch in ".eE") else r + ".0"


def _c_string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def generate_header(params: StageParams, guid: str) -> str:
    """Text of the generated C header ``stage_params.h``."""
    variables = fmu_variables(params)
    kinds = {"input": "KIND_INPUT", "output": "KIND_OUTPUT", "tunable": "KIND_TUNABLE", "fixed": "KIND_FIXED"}
    lines = [
        "/* Generated by services/stage/fmu_build.py from stage.toml -- do not edit. */",
        "#ifndef STAGE_PARAMS_H",
        "#define STAGE_PARAMS_H",
        "",
        f"#define STAGE_GUID {_c_string(guid)}",
        f"#define N_MODES {params.n_modes}",
        f"#define N_FLOOR {params.disturbance.floor.freq_hz.size}",
        f"#define N_REAL {len(variables)}",
        f"#define VR_SEED {len(variables)}",
        f"#define VR_BOOLEAN_BASE {len(variables) + 1}",
        f"#define N_BOOLEAN {len(BOOLEAN_SWITCHES)}",
        f"#define STAGE_DEFAULT_SEED {DEFAULT_SEED}",
        "enum { KIND_INPUT, KIND_OUTPUT, KIND_TUNABLE, KIND_FIXED };",
        "",
    ]
    seen: set[str] = set()
    for vr, var in enumerate(variables):
        if var.group not in seen:
            seen.add(var.group)
            lines.append(f"#define VR_{var.group.upper()} {vr}")
    # groups of zero length still need their offset (e.g. no modes)
    for group in ("mode_freq", "mode_damping", "mode_input", "mode_output", "floor_freq", "floor_amplitude"):
        if group not in seen:
            lines.append(f"#define VR_{group.upper()} 0")
    for i, (name, _) in enumerate(BOOLEAN_SWITCHES):
        lines.append(f"#define B_{name.upper()} {i}")
    lines.append("")
    lines.append("static const double stage_real_default[N_REAL] = {")
    lines += [f"    {_c_double(v.start)},  /* {vr}: {v.name} */" for vr, v in enumerate(variables)]
    lines.append("};")
    lines.append("static const unsigned char stage_real_kind[N_REAL] = {")
    lines += [f"    {kinds[v.kind]}," for v in variables]
    lines.append("};")
    lines.append("static const char *const stage_real_name[N_REAL] = {")
    lines += [f"    {_c_string(v.name)}," for v in variables]
    lines.append("};")
    lines.append(
        "static const int stage_boolean_default[N_BOOLEAN] = {"
        + ", ".join("1" for _ in BOOLEAN_SWITCHES)
        + "};"
    )
    names = ", ".join(_c_string(n) for n, _ in BOOLEAN_SWITCHES)
    lines.append(f"static const char *const stage_boolean_name[N_BOOLEAN] = {{{names}}};")
    lines += ["", "#endif", ""]
    return "\n".join(lines)


def generate_model_description(
    params: StageParams, guid: str, version: str, generated_at: str | None = None
) -> str:
    """Text of ``modelDescription.xml`` (FMI 2.0, co-simulation; a valid source FMU too).

    ``generated_at``: ``generationDateAndTime`` (ISO 8601 UTC; default now)."""
    if generated_at is None:
        generated_at = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    variables = fmu_variables(params)
    root = ET.Element(
        "fmiModelDescription",
        {
            "fmiVersion": "2.0",
            "modelName": "stagehil_stage",
            "guid": guid,
            "description": "6-DOF FPD scan stage: rigid body + flexible modes, exact ZOH, disturbances",
            "generationTool": "stagehil stagehil.stage.fmu_build",
            "generationDateAndTime": generated_at,
            "author": AUTHOR,
            "license": LICENSE,
            "version": version,
            "variableNamingConvention": "structured",
            "numberOfEventIndicators": "0",
        },
    )
    ET.SubElement(
        root,
        "CoSimulation",
        {
            "modelIdentifier": MODEL_IDENTIFIER,
            "needsExecutionTool": "false",
            "canHandleVariableCommunicationStepSize": "true",
            "canInterpolateInputs": "false",
            "maxOutputDerivativeOrder": "0",
            "canRunAsynchronuously": "false",
            "canBeInstantiatedOnlyOncePerProcess": "false",
            "canNotUseMemoryManagementFunctions": "true",
            "canGetAndSetFMUstate": "true",
            "canSerializeFMUstate": "true",
            "providesDirectionalDerivative": "false",
        },
    )
    sources = ET.SubElement(root.find("CoSimulation"), "SourceFiles")
    for name in SOURCE_UNITS:
        ET.SubElement(sources, "File", {"name": name})
    units = ET.SubElement(root, "UnitDefinitions")
    for name, exps in _UNITS.items():
        u = ET.SubElement(units, "Unit", {"name": name})
        ET.SubElement(u, "BaseUnit", {k: str(e) for k, e in exps.items()})
    cats = ET.SubElement(root, "LogCategories")
    for name, desc in (
        ("logEvents", "initialisation, discretisation and time re-synchronisation events (debug)"),
        ("logStatusWarning", "warnings"),
        ("logStatusError", "errors, e.g. rejected parameters (always reported)"),
    ):
        ET.SubElement(cats, "Category", {"name": name, "description": desc})
    ET.SubElement(
        root,
        "DefaultExperiment",
        {"startTime": "0.0", "stopTime": "1.0", "stepSize": repr(DEFAULT_STEP_SIZE)},
    )
    mv = ET.SubElement(root, "ModelVariables")
    outputs: list[int] = []
    for vr, var in enumerate(variables):
        attrs = {"name": var.name, "valueReference": str(vr), "description": var.description}
        real: dict[str, str] = {}
        if var.kind == "input":
            attrs.update(causality="input", variability="continuous")
            real["start"] = repr(var.start)
        elif var.kind == "output":
            attrs.update(causality="output", variability="continuous", initial="calculated")
            outputs.append(vr + 1)
        else:
            attrs.update(causality="parameter", variability=var.kind, initial="exact")
            real["start"] = repr(var.start)
        if var.unit is not None:
            real["unit"] = var.unit
        sv = ET.SubElement(mv, "ScalarVariable", attrs)
        ET.SubElement(sv, "Real", real)
    n_real = len(variables)
    sv = ET.SubElement(
        mv,
        "ScalarVariable",
        {
            "name": "seed",
            "valueReference": str(n_real),
            "description": "seed of the sensor noise and of the floor-vibration phases",
            "causality": "parameter",
            "variability": "fixed",
            "initial": "exact",
        },
    )
    ET.SubElement(sv, "Integer", {"start": str(DEFAULT_SEED)})
    for i, (name, desc) in enumerate(BOOLEAN_SWITCHES):
        sv = ET.SubElement(
            mv,
            "ScalarVariable",
            {
                "name": name,
                "valueReference": str(n_real + 1 + i),
                "description": desc,
                "causality": "parameter",
                "variability": "tunable",
                "initial": "exact",
            },
        )
        ET.SubElement(sv, "Boolean", {"start": "true"})
    ms = ET.SubElement(root, "ModelStructure")
    out_el = ET.SubElement(ms, "Outputs")
    for idx in outputs:  # no direct feedthrough: outputs depend on the state only
        ET.SubElement(out_el, "Unknown", {"index": str(idx), "dependencies": ""})
    init_el = ET.SubElement(ms, "InitialUnknowns")
    for idx in outputs:
        ET.SubElement(init_el, "Unknown", {"index": str(idx)})
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def fmi2_platform() -> str:
    """FMI 2.0 platform folder name of this machine (``binaries/<platform>``)."""
    import fmpy

    return fmpy.platform


def _source_files() -> list[Path]:
    d = stage_fmu_dir()
    files = sorted(d.glob("*.c")) + sorted(d.glob("*.h")) + sorted((d / "vendor" / "fmi2").glob("*.h"))
    return [*files, Path(__file__).resolve(), Path(__file__).resolve().with_name("params.py")]


class FmuBuildError(RuntimeError):
    """The FMU could not be compiled (no gcc, or gcc failed); the message says why."""


def _compiler_id() -> str:
    try:
        res = subprocess.run(
            ["gcc", "-dumpfullversion", "-dumpversion"], capture_output=True, text=True, check=True
        )
    except (OSError, subprocess.CalledProcessError) as exc:
        raise FmuBuildError(f"gcc is needed to build the stage FMU: {exc}") from exc
    return res.stdout.strip()


def build_hash(params_path: Path) -> str:
    """Hex digest identifying a build: C sources, generator, parameter file, compiler and flags."""
    h = hashlib.sha256()
    for f in _source_files():
        h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    h.update(Path(params_path).read_bytes() + b"\0")
    h.update(" ".join(CFLAGS).encode() + b"\0" + _compiler_id().encode() + b"\0" + fmi2_platform().encode())
    return h.hexdigest()[:20]


def cache_root() -> Path:
    """Cache base: ``$STAGEHIL_CACHE``, else ``$XDG_CACHE_HOME/stagehil``, else ``~/.cache/stagehil``."""
    env = os.environ.get("STAGEHIL_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "stagehil"


def _zip_fmu(fmu: Path, files: dict[str, Path]) -> None:
    with zipfile.ZipFile(fmu, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for arcname, path in files.items():
            info = zipfile.ZipInfo(arcname, date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, path.read_bytes())


def _compile_into(work: Path, params: StageParams, digest: str) -> Path:
    guid = "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, f"stagehil-stage-fmu:{digest}")) + "}"
    src_dir = stage_fmu_dir()
    (work / "stage_params.h").write_text(generate_header(params, guid))
    (work / "modelDescription.xml").write_text(generate_model_description(params, guid, digest))
    lib = work / f"{MODEL_IDENTIFIER}.so"
    cmd = [
        "gcc",
        *CFLAGS,
        "-I",
        str(src_dir / "vendor" / "fmi2"),
        "-I",
        str(work),
        str(src_dir / "stage.c"),
        "-o",
        str(lib),
        "-lm",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    (work / "build.log").write_text(" ".join(cmd) + "\n" + res.stdout + res.stderr)
    if res.returncode != 0:
        raise FmuBuildError(f"gcc failed building the stage FMU:\n{res.stderr}")
    fmu = work / f"{MODEL_IDENTIFIER}.fmu"
    _zip_fmu(
        fmu,
        {
            "modelDescription.xml": work / "modelDescription.xml",
            f"binaries/{fmi2_platform()}/{MODEL_IDENTIFIER}.so": lib,
            "sources/stage.c": src_dir / "stage.c",
            "sources/stage_params.h": work / "stage_params.h",
            **{f"sources/{h.name}": h for h in sorted((src_dir / "vendor" / "fmi2").glob("*.h"))},
            "documentation/licenses/fmi2-LICENSE.txt": src_dir / "vendor" / "fmi2" / "LICENSE.txt",
        },
    )
    return fmu


def fmu_copy_path(out: Path | str) -> Path:
    """Where :func:`build_fmu` copies the FMU for ``out``: ``out`` itself if it ends in ``.fmu`` and
    is not a directory, else ``out/stage.fmu``."""
    out = Path(out)
    return out / f"{MODEL_IDENTIFIER}.fmu" if out.is_dir() or out.suffix != ".fmu" else out


def build_fmu(out: Path | None = None, params: Path | None = None, *, cache_dir: Path | None = None) -> Path:
    """Build (or fetch from the cache) the stage FMU and return the path of the ``.fmu``.

    ``params``: the ``stage.toml`` to use (default ``stage_fmu/stage.toml``); ``out``: also copy the
    FMU there (a path ending in ``.fmu``, else a directory that receives ``stage.fmu``) and return
    that path; ``cache_dir``: cache base directory (default ``cache_root()``).
    """
    params_path = Path(params) if params is not None else default_params_path()
    stage = load_stage_params(params_path)  # validates, with a message naming the bad parameter
    digest = build_hash(params_path)
    root = Path(cache_dir) if cache_dir is not None else cache_root()
    final_dir = root / "fmu" / digest
    fmu = final_dir / f"{MODEL_IDENTIFIER}.fmu"
    if not fmu.is_file():
        (root / "fmu").mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(prefix=f".tmp-{digest}-", dir=root / "fmu"))
        try:
            _compile_into(work, stage, digest)
            try:
                work.rename(final_dir)  # atomic publish; loses harmlessly to a concurrent builder
            except OSError:
                if not fmu.is_file():
                    raise
        finally:
            if work.exists():
                shutil.rmtree(work, ignore_errors=True)
    if out is not None:
        out = fmu_copy_path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(out, fmu.read_bytes())  # never through a symlink planted at out
        return out
    return fmu
