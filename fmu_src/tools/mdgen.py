"""Generate an FMU's modelDescription.xml and its C variable table from one TOML spec.

The spec (modelDescription/<model>.toml) is the single source of truth for every variable's
name, value reference (its position), causality, variability, unit, start, min and max. Both
outputs are written from the same parsed list, so the XML and the C cannot disagree.

One spec serves both FMI versions: `load_spec(path, fmi=2 | 3)`. A variable with `fmi = [3]`
exists in the FMI 3.0 FMU only (the independent variable `time`, the controller's derivative
inputs); such variables come after every common one, so the common variables keep their value
references in both versions. The XML is FMI 2.0's (ScalarVariable, indices) or FMI 3.0's
(Float64, value references); FMI 3.0's sources/buildDescription.xml comes from the same spec.

    python fmu_src/tools/mdgen.py modelDescription/plant.toml [--fmi 3] --xml OUT.xml --header OUT.h
"""
from __future__ import annotations

import argparse
import math
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

# SI base-unit exponents of every unit a spec may use (FMI 2.0 <BaseUnit>).
UNITS: dict[str, dict[str, int]] = {
    "1": {},  # a count (encoder bits, a seed)
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "rad/s2": {"rad": 1, "s": -2},
    "rad/s3": {"rad": 1, "s": -3},
    "s": {"s": 1},
    "1/s": {"s": -1},
    "m": {"m": 1},
    "m/s2": {"m": 1, "s": -2},
    "kg": {"kg": 1},
    "kg.m2": {"kg": 1, "m": 2},
    "A": {"A": 1},
    "V": {"kg": 1, "m": 2, "s": -3, "A": -1},
    "V/s": {"kg": 1, "m": 2, "s": -4, "A": -1},
    "V/s2": {"kg": 1, "m": 2, "s": -5, "A": -1},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "H": {"kg": 1, "m": 2, "s": -2, "A": -2},
    "Ohm": {"kg": 1, "m": 2, "s": -3, "A": -2},
    "V.s/rad": {"kg": 1, "m": 2, "s": -2, "A": -1, "rad": -1},
    "N.m/A": {"kg": 1, "m": 2, "s": -2, "A": -1},
}
DISPLAY_UNITS: dict[str, dict[str, float]] = {"rad": {"deg": 180.0 / math.pi}}

CAUSALITIES = ("parameter", "calculatedParameter", "input", "output", "local", "independent")
VARIABILITIES = ("fixed", "tunable", "continuous")
# FMI 2.0, section 2.2.7: the combinations of causality and variability that are allowed here
ALLOWED_VARIABILITY = {"parameter": {"fixed", "tunable"}, "calculatedParameter": {"fixed", "tunable"},
                       "input": {"continuous"}, "output": {"continuous"}, "local": set(VARIABILITIES),
                       "independent": {"continuous"}}
FMI_VERSIONS = (2, 3)
NO_MIN = -1.0e300
NO_MAX = 1.0e300


@dataclass
class Var:
    name: str
    vr: int
    causality: str
    variability: str
    description: str
    unit: str | None = None
    display_unit: str | None = None
    start: float | None = None
    min: float | None = None
    max: float | None = None
    positive: bool = False
    dependencies: list[str] | None = None
    initial_dependencies: list[str] | None = None  # as written in the spec (names, base names, "$parameters")
    derivative_of: str | None = None  # an input carrying the order-th derivative of this input over a step
    order: int = 0
    c_name: str = field(default="")


@dataclass
class Spec:
    fmu: dict
    variables: list[Var]
    fmi: int = 2

    def sources(self) -> list[str]:
        """The C files in sources/: the spec's model files and this version's API file."""
        return sorted(list(self.fmu["sources"]) + [f"fmi{self.fmi}_api.c"])

    def index_of(self, name: str) -> int:
        """1-based index in ModelVariables, as ModelStructure wants it."""
        for i, v in enumerate(self.variables):
            if v.name == name:
                return i + 1
        raise ValueError(f"unknown variable {name!r} in dependencies")


class SpecError(ValueError):
    pass


def c_identifier(name: str) -> str:
    return name.replace("[", "_").replace("]", "").replace(".", "_")


def each_element(names: list[str] | None, i: int) -> list[str] | None:
    """A dependency list of an array's element i: "{i}" stands for its own index (u_P[{i}])."""
    return None if names is None else [n.replace("{i}", str(i)) for n in names]


def load_spec(path: Path, fmi: int = 2) -> Spec:
    if fmi not in FMI_VERSIONS:
        raise SpecError(f"FMI version {fmi} (one of {FMI_VERSIONS})")
    raw = tomllib.loads(path.read_text())
    fmu = raw["fmu"]
    variables: list[Var] = []
    seen_own = None
    for entry in raw["variable"]:
        versions = tuple(entry.get("fmi", FMI_VERSIONS))
        if any(v not in FMI_VERSIONS for v in versions) or not versions:
            raise SpecError(f"{path}: {entry['name']}: fmi = {list(versions)}")
        if versions != FMI_VERSIONS:
            seen_own = entry["name"]
        elif seen_own is not None:
            raise SpecError(f"{path}: {entry['name']} (in every version) comes after {seen_own} (not): "
                            "version-specific variables go last, so that value references agree")
        if fmi not in versions:
            continue
        size = entry.get("size")
        pattern = "{}{}" if entry.get("flat_index") else "{}[{}]"
        names = [entry["name"]] if size is None else [pattern.format(entry["name"], i) for i in range(1, size + 1)]
        for k, name in enumerate(names):
            def pick(key: str):
                value = entry.get(key)
                if size is not None and isinstance(value, list):
                    if len(value) != size:
                        raise SpecError(f"{path}: {entry['name']}.{key} must have {size} entries")
                    return value[k]
                return value
            desc = entry.get("description", "").replace("{i}", str(k + 1))
            var = Var(
                name=name,
                vr=len(variables),
                causality=entry["causality"],
                variability=entry["variability"],
                description=desc,
                unit=entry.get("unit"),
                display_unit=entry.get("displayUnit"),
                start=pick("start"),
                min=entry.get("min"),
                max=entry.get("max"),
                positive=bool(entry.get("positive", False)),
                dependencies=each_element(entry.get("dependencies"), k + 1),
                initial_dependencies=each_element(entry.get("initial_dependencies"), k + 1),
                derivative_of=None if entry.get("derivative_of") is None
                else entry["derivative_of"].replace("{i}", str(k + 1)),
                order=int(entry.get("order", 0)),
                c_name=c_identifier(name),
            )
            check_var(path, var)
            variables.append(var)
    names = [v.name for v in variables]
    if len(set(names)) != len(names):
        raise SpecError(f"{path}: duplicate variable names")
    spec = Spec(fmu=fmu, variables=variables, fmi=fmi)
    if fmi == 3 and sum(v.causality == "independent" for v in variables) != 1:
        raise SpecError(f"{path}: an FMI 3.0 FMU needs exactly one independent variable")
    for v in variables:
        if v.derivative_of is not None:
            base = [w for w in variables if w.name == v.derivative_of]
            if v.causality != "input" or not base or base[0].causality != "input" or v.order < 1:
                raise SpecError(f"{path}: {v.name}: derivative_of must name an input, from an input, order >= 1")
        if initial_of(v) == "calculated":
            initial_knowns(spec, v)  # raises SpecError for a name that is not a known
        elif v.initial_dependencies is not None:
            raise SpecError(f"{path}: {v.name}: initial_dependencies on a variable that is not an initial unknown")
    return spec


def initial_knowns(spec: Spec, v: Var) -> list[Var]:
    """The knowns an initial unknown depends on in initialisation mode, in value-reference order.

    `initial_dependencies` in the spec lists variable names, base names of arrays ("q0" for
    q0[1], q0[2]) and "$parameters" (every parameter). Without it: the output's `dependencies`
    (inputs) and every parameter. A known is an input or a parameter (initial="exact")."""
    spec_deps = v.initial_dependencies
    if spec_deps is None:
        spec_deps = list(v.dependencies or []) + ["$parameters"]
    chosen: set[int] = set()
    for d in spec_deps:
        if d == "$parameters":
            hits = [w for w in spec.variables if w.causality == "parameter"]
        else:
            hits = [w for w in spec.variables if w.name == d or w.name.startswith(d + "[")]
            if not hits:
                raise SpecError(f"{v.name}: initial dependency {d!r} is no variable")
        for w in hits:
            if w.causality not in ("input", "parameter"):
                raise SpecError(f"{v.name}: initial dependency {w.name} is not an input or a parameter")
            chosen.add(w.vr)
    return [w for w in spec.variables if w.vr in chosen]


def check_var(path: Path, v: Var) -> None:
    where = f"{path}: {v.name}"
    if v.causality not in CAUSALITIES:
        raise SpecError(f"{where}: causality {v.causality!r}")
    if v.variability not in VARIABILITIES:
        raise SpecError(f"{where}: variability {v.variability!r}")
    if v.variability not in ALLOWED_VARIABILITY[v.causality]:
        raise SpecError(f"{where}: a {v.causality} cannot be {v.variability}")
    if v.unit is not None and v.unit not in UNITS:
        raise SpecError(f"{where}: unit {v.unit!r} has no definition in mdgen.UNITS")
    if v.causality == "independent" and (v.start is not None or v.unit not in (None, "s")):
        raise SpecError(f"{where}: the independent variable has no start and its unit is s")
    needs_start = v.causality in ("parameter", "input")
    if needs_start and v.start is None:
        raise SpecError(f"{where}: a {v.causality} needs a start value")
    if not needs_start and v.start is not None:
        raise SpecError(f"{where}: a {v.causality} has no start value (it is calculated)")
    if v.positive:
        if v.min is not None:
            raise SpecError(f"{where}: positive and min are exclusive")
        v.min = 0.0  # FMI's min is inclusive: the description says the bound is strict
        v.description = f"{v.description} (> 0)" if v.description else "(> 0)"
    if v.start is not None:
        if not math.isfinite(v.start):
            raise SpecError(f"{where}: start must be finite")
        if v.min is not None and (v.start < v.min or (v.positive and v.start <= 0.0)):
            raise SpecError(f"{where}: start below min")
        if v.max is not None and v.start > v.max:
            raise SpecError(f"{where}: start above max")


def starts(spec: Spec) -> dict[str, float]:
    return {v.name: v.start for v in spec.variables if v.start is not None}


def controller_h_lim(start: dict[str, float]) -> float:
    """h_lim_hat of the controller's start values: gains (29) and the sampled current loop's limit
    min_i (L_hat_i/R_hat_i) ln((gamma_I + R_hat_i)/(gamma_I - R_hat_i)), halved with
    delay_samples = 1 (the C code's compute_design and step_limit; tests/test_drive.py checks
    that the FMU reports this value)."""
    b, g0 = start["beta"], start["gamma_0"]
    gs = [start[f"gamma_s{i}"] for i in range(1, 5)]
    ge = [start[f"gamma_e{i}"] for i in range(1, 6)]
    gI = [start[f"gamma_I{i}"] for i in range(1, 6)]
    L = [start["L_hat[1]"], start["L_hat[2]"]]
    R = [start["R_hat[1]"], start["R_hat[2]"]]
    rho_l = start["rho_l"] if start["rho_l"] > 0.0 else max(L)
    gamma_s = gs[0] * g0 * b * b + gs[1] * g0 * b + gs[2] * b + gs[3]
    gamma_e = ge[0] * gamma_s + ge[1] * g0 * b * b + ge[2] * g0 * b + ge[3] * b + ge[4]
    gamma_I = (gI[0] * gamma_s + gI[1] * gamma_e + gI[2] * b * b + 0.25 * rho_l * b + gI[3]
               + gI[4] / (gamma_s * gamma_s))
    h = min((Li / Ri) * math.log((gamma_I + Ri) / (gamma_I - Ri)) for Li, Ri in zip(L, R) if gamma_I > Ri)
    return 0.5 * h if start["delay_samples"] == 1.0 else h


# what a spec's stepSize may name instead of a number: "<fraction> <name>"
STEP_OF = {"h_lim_hat": controller_h_lim}


def step_size(spec: Spec) -> float:
    """The DefaultExperiment's stepSize: a number, or "0.5 h_lim_hat" (a fraction of a quantity
    that mdgen computes from the spec's own start values, so the XML cannot disagree with them)."""
    value = spec.fmu["stepSize"]
    if not isinstance(value, str):
        return float(value)
    fraction, _, name = value.partition(" ")
    if name not in STEP_OF:
        raise SpecError(f"stepSize {value!r}: a number or '<fraction> <{' | '.join(STEP_OF)}>'")
    return float(fraction) * STEP_OF[name](starts(spec))


def fmt(x: float) -> str:
    return repr(float(x))


def initial_of(v: Var) -> str | None:
    if v.causality == "parameter" or v.causality == "input":
        return None  # default 'exact'
    if v.causality in ("output", "calculatedParameter"):
        return "calculated"
    return None


def render_xml(spec: Spec) -> str:
    if spec.fmi == 3:
        return render_xml3(spec)
    f = spec.fmu
    used_units = sorted({v.unit for v in spec.variables if v.unit})
    out = ['<?xml version="1.0" encoding="UTF-8"?>']
    out.append(
        '<fmiModelDescription fmiVersion="2.0"'
        f' modelName={quoteattr(f["modelName"])} guid={quoteattr(f["guid"])}'
        f' description={quoteattr(f["description"])} author={quoteattr(f["author"])}'
        f' version={quoteattr(f["version"])} generationTool={quoteattr(f["generationTool"])}'
        ' variableNamingConvention="structured"'
        f' numberOfEventIndicators="0">'
    )
    out.append(
        f'  <CoSimulation modelIdentifier={quoteattr(f["modelIdentifier"])}'
        ' canHandleVariableCommunicationStepSize="true"'
        f' canInterpolateInputs="{"true" if f.get("canInterpolateInputs") else "false"}"'
        ' maxOutputDerivativeOrder="0" canRunAsynchronuously="false"'
        ' canBeInstantiatedOnlyOncePerProcess="false" canNotUseMemoryManagementFunctions="true"'
        ' canGetAndSetFMUstate="true" canSerializeFMUstate="true"'
        ' providesDirectionalDerivative="false">'
    )
    out.append("    <SourceFiles>")
    for src in spec.sources():
        out.append(f"      <File name={quoteattr(src)}/>")
    out.append("    </SourceFiles>")
    out.append("  </CoSimulation>")
    out.append("  <UnitDefinitions>")
    for u in used_units:
        base = " ".join(f'{k}="{e}"' for k, e in UNITS[u].items())
        out.append(f"    <Unit name={quoteattr(u)}>")
        out.append(f"      <BaseUnit {base}/>")
        for du, factor in DISPLAY_UNITS.get(u, {}).items():
            out.append(f'      <DisplayUnit name="{du}" factor="{fmt(factor)}"/>')
        out.append("    </Unit>")
    out.append("  </UnitDefinitions>")
    out.append("  <LogCategories>")
    for name, desc in LOG_CATEGORIES:
        out.append(f"    <Category name={quoteattr(name)} description={quoteattr(desc)}/>")
    out.append("  </LogCategories>")
    out.append(
        f'  <DefaultExperiment startTime="0.0" stopTime="{fmt(f["stopTime"])}"'
        f' stepSize="{fmt(step_size(spec))}"/>'
    )
    out.append("  <ModelVariables>")
    for v in spec.variables:
        attrs = [f"name={quoteattr(v.name)}", f'valueReference="{v.vr}"']
        if v.description:
            attrs.append(f"description={quoteattr(v.description)}")
        attrs.append(f'causality="{v.causality}"')
        attrs.append(f'variability="{v.variability}"')
        init = initial_of(v)
        if init:
            attrs.append(f'initial="{init}"')
        real = []
        if v.unit:
            real.append(f"unit={quoteattr(v.unit)}")
        if v.display_unit:
            real.append(f"displayUnit={quoteattr(v.display_unit)}")
        if v.min is not None:
            real.append(f'min="{fmt(v.min)}"')
        if v.max is not None:
            real.append(f'max="{fmt(v.max)}"')
        if v.start is not None:
            real.append(f'start="{fmt(v.start)}"')
        out.append(f"    <!-- {v.vr + 1} -->")
        out.append(f"    <ScalarVariable {' '.join(attrs)}>")
        out.append(f"      <Real {' '.join(real)}/>".replace("<Real />", "<Real/>"))
        out.append("    </ScalarVariable>")
    out.append("  </ModelVariables>")
    out.append("  <ModelStructure>")
    outputs = [v for v in spec.variables if v.causality == "output"]
    if outputs:
        out.append("    <Outputs>")
        for v in outputs:
            out.append(f"      {unknown_xml(spec, v)}")
        out.append("    </Outputs>")
    initial = [v for v in spec.variables if initial_of(v) == "calculated"]
    if initial:
        out.append("    <InitialUnknowns>")
        for v in initial:
            # the true dependencies: without the attribute FMI 2.0 means "every known", which makes
            # an importer see an algebraic loop through the plant at initialisation
            deps = " ".join(str(w.vr + 1) for w in initial_knowns(spec, v))
            out.append(f'      <Unknown index="{spec.variables.index(v) + 1}" dependencies="{deps}"/>')
        out.append("    </InitialUnknowns>")
    out.append("  </ModelStructure>")
    out.append("</fmiModelDescription>")
    return "\n".join(out) + "\n"


def render_xml3(spec: Spec) -> str:
    """FMI 3.0 co-simulation modelDescription.xml: the same variables as FMI 2.0 (same names,
    value references, units, display units) as scalar Float64, plus the FMI 3.0-only ones."""
    f = spec.fmu
    used_units = sorted({v.unit for v in spec.variables if v.unit})
    out = ['<?xml version="1.0" encoding="UTF-8"?>']
    out.append(
        '<fmiModelDescription fmiVersion="3.0"'
        f' modelName={quoteattr(f["modelName"])} instantiationToken={quoteattr(f["guid"])}'
        f' description={quoteattr(f["description"])} author={quoteattr(f["author"])}'
        f' version={quoteattr(f["version"])} generationTool={quoteattr(f["generationTool"])}'
        ' variableNamingConvention="structured">'
    )
    out.append(
        f'  <CoSimulation modelIdentifier={quoteattr(f["modelIdentifier"])}'
        ' canHandleVariableCommunicationStepSize="true"'
        ' canBeInstantiatedOnlyOncePerProcess="false"'
        ' canGetAndSetFMUState="true" canSerializeFMUState="true"'
        ' providesDirectionalDerivatives="false" providesAdjointDerivatives="false"'
        ' providesPerElementDependencies="false"'
        ' maxOutputDerivativeOrder="0" providesIntermediateUpdate="false"'
        ' canReturnEarlyAfterIntermediateUpdate="false" hasEventMode="false"'
        ' providesEvaluateDiscreteStates="false"/>'
    )
    out.append("  <UnitDefinitions>")
    for u in used_units:
        base = " ".join(f'{k}="{e}"' for k, e in UNITS[u].items())
        out.append(f"    <Unit name={quoteattr(u)}>")
        out.append(f"      <BaseUnit {base}/>")
        for du, factor in DISPLAY_UNITS.get(u, {}).items():
            out.append(f'      <DisplayUnit name="{du}" factor="{fmt(factor)}"/>')
        out.append("    </Unit>")
    out.append("  </UnitDefinitions>")
    out.append("  <LogCategories>")
    for name, desc in LOG_CATEGORIES:
        out.append(f"    <Category name={quoteattr(name)} description={quoteattr(desc)}/>")
    out.append("  </LogCategories>")
    out.append(
        f'  <DefaultExperiment startTime="0.0" stopTime="{fmt(f["stopTime"])}"'
        f' stepSize="{fmt(step_size(spec))}"/>'
    )
    out.append("  <ModelVariables>")
    for v in spec.variables:
        attrs = [f"name={quoteattr(v.name)}", f'valueReference="{v.vr}"']
        if v.description:
            attrs.append(f"description={quoteattr(v.description)}")
        attrs.append(f'causality="{v.causality}"')
        attrs.append(f'variability="{v.variability}"')
        init = initial_of(v)
        if init:
            attrs.append(f'initial="{init}"')
        if v.unit:
            attrs.append(f"unit={quoteattr(v.unit)}")
        if v.display_unit:
            attrs.append(f"displayUnit={quoteattr(v.display_unit)}")
        if v.min is not None:
            attrs.append(f'min="{fmt(v.min)}"')
        if v.max is not None:
            attrs.append(f'max="{fmt(v.max)}"')
        if v.start is not None:
            attrs.append(f'start="{fmt(v.start)}"')
        out.append(f"    <Float64 {' '.join(attrs)}/>")
    out.append("  </ModelVariables>")
    out.append("  <ModelStructure>")
    for v in spec.variables:
        if v.causality == "output":
            if v.dependencies is None:
                out.append(f'    <Output valueReference="{v.vr}"/>')
                continue
            deps = [spec.variables[spec.index_of(d) - 1] for d in v.dependencies]
            if any(d.causality != "input" for d in deps):
                raise SpecError(f"{v.name}: an output depends on inputs only")
            kinds = " ".join("dependent" for _ in deps)
            extra = f' dependenciesKind="{kinds}"' if deps else ""
            out.append(f'    <Output valueReference="{v.vr}" dependencies="{" ".join(str(d.vr) for d in deps)}"{extra}/>')
    for v in spec.variables:
        if initial_of(v) == "calculated":
            deps = " ".join(str(w.vr) for w in initial_knowns(spec, v))
            out.append(f'    <InitialUnknown valueReference="{v.vr}" dependencies="{deps}"/>')
    out.append("  </ModelStructure>")
    out.append("</fmiModelDescription>")
    return "\n".join(out) + "\n"


def render_build_description(spec: Spec) -> str:
    """FMI 3.0 sources/buildDescription.xml: every C file of sources/, headers beside them, libm."""
    out = ['<?xml version="1.0" encoding="UTF-8"?>', '<fmiBuildDescription fmiVersion="3.0">',
           f'  <BuildConfiguration modelIdentifier={quoteattr(spec.fmu["modelIdentifier"])}>',
           '    <SourceFileSet language="C11">']
    out += [f"      <SourceFile name={quoteattr(src)}/>" for src in spec.sources()]
    out += ["    </SourceFileSet>", '    <Library name="m" external="true" description="the C math library (not on Windows)"/>',
            "  </BuildConfiguration>", "</fmiBuildDescription>"]
    return "\n".join(out) + "\n"


def unknown_xml(spec: Spec, v: Var) -> str:
    idx = spec.variables.index(v) + 1
    if v.dependencies is None:
        return f'<Unknown index="{idx}"/>'
    for d in v.dependencies:
        if spec.variables[spec.index_of(d) - 1].causality != "input":
            raise SpecError(f"{v.name}: depends on {d}, which is not an input")
    deps = " ".join(str(spec.index_of(d)) for d in v.dependencies)
    kinds = " ".join("dependent" for _ in v.dependencies)
    if not deps:
        return f'<Unknown index="{idx}" dependencies=""/>'
    return f'<Unknown index="{idx}" dependencies="{deps}" dependenciesKind="{kinds}"/>'


# The log categories every FMU of this project offers; fmu_instance.c uses the same order.
LOG_CATEGORIES = [
    ("logStatusError", "errors: refused calls, invalid values, failed steps"),
    ("logStatusWarning", "warnings, e.g. a design outside the paper's guarantee"),
    ("logEvents", "initialisation, reset and state save/restore"),
    ("logCalls", "a trace of every FMI function call"),
]


def render_log_header() -> str:
    lines = [
        "/* Generated by fmu_src/tools/mdgen.py -- do not edit. */",
        "#ifndef FMU_LOG_CATEGORIES_H",
        "#define FMU_LOG_CATEGORIES_H",
        "typedef enum {",
    ]
    lines += [f"    FMU_{name.upper()} = {i}," for i, (name, _) in enumerate(LOG_CATEGORIES)]
    lines += [f"    FMU_N_LOG_CATEGORIES = {len(LOG_CATEGORIES)}", "} fmu_log_category;", ""]
    names = ", ".join(f'"{name}"' for name, _ in LOG_CATEGORIES)
    lines += [f"#define FMU_LOG_CATEGORY_NAMES {{{names}}}", "#endif", ""]
    return "\n".join(lines)


CAUS_C = {c: f"FMU_{c.upper()}" for c in CAUSALITIES}
VARI_C = {v: f"FMU_{v.upper()}" for v in VARIABILITIES}


def render_header(spec: Spec) -> str:
    f = spec.fmu
    guard = f"{f['modelIdentifier'].upper()}_VARS_H"
    lines = [
        "/* Generated by fmu_src/tools/mdgen.py from modelDescription/ -- do not edit. */",
        f"#ifndef {guard}",
        f"#define {guard}",
        '#include "fmu_instance.h"',
        "",
        f'#define MODEL_IDENTIFIER_STR "{f["modelIdentifier"]}"',
        f'#define MODEL_GUID "{f["guid"]}"',
        f"#define N_VARS {len(spec.variables)}",
        "",
    ]
    for v in spec.variables:
        lines.append(f"#define VR_{v.c_name} {v.vr}")
    lines.append("")
    lines.append("static const fmu_var_t MODEL_VARS[N_VARS] = {")
    for v in spec.variables:
        lo = NO_MIN if v.min is None else v.min
        hi = NO_MAX if v.max is None else v.max
        start = 0.0 if v.start is None else v.start
        lines.append(
            f'    {{"{v.name}", {CAUS_C[v.causality]}, {VARI_C[v.variability]}, '
            f"{fmt(start)}, {fmt(lo)}, {fmt(hi)}, {1 if v.positive else 0}}},"
        )
    lines.append("};")
    lines.append("")
    ders = [v for v in spec.variables if v.derivative_of is not None]
    lines.append(f"/* inputs carrying derivatives of other inputs over the next step (FMI {spec.fmi}.0 build) */")
    lines.append(f"#define N_DERIVATIVE_INPUTS {len(ders)}")
    if ders:
        lines.append("static const fmu_derivative_input MODEL_DERIVATIVE_INPUTS[N_DERIVATIVE_INPUTS] = {")
        for v in ders:
            of = next(w for w in spec.variables if w.name == v.derivative_of)
            lines.append(f"    {{VR_{v.c_name}, VR_{of.c_name}, {v.order}}},")
        lines.append("};")
    else:
        lines.append("#define MODEL_DERIVATIVE_INPUTS NULL")
    lines.append("")
    lines.append(f"#endif /* {guard} */")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("spec", type=Path, help="modelDescription/<model>.toml")
    ap.add_argument("--fmi", type=int, default=2, choices=FMI_VERSIONS, help="FMI version")
    ap.add_argument("--xml", type=Path, help="write modelDescription.xml here")
    ap.add_argument("--header", type=Path, help="write the C variable table here")
    ap.add_argument("--log-header", type=Path, help="write the C log-category enum here")
    args = ap.parse_args(argv)
    try:
        spec = load_spec(args.spec, args.fmi)
    except (SpecError, KeyError, tomllib.TOMLDecodeError) as exc:
        print(f"mdgen: {args.spec}: {exc}", file=sys.stderr)
        return 2
    if args.xml:
        args.xml.write_text(render_xml(spec))
    if args.header:
        args.header.write_text(render_header(spec))
    if args.log_header:
        args.log_header.write_text(render_log_header())
    return 0


if __name__ == "__main__":
    sys.exit(main())
