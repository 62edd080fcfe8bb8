"""Find the weight bytes a compiled function copies: data-movement ops over model parameters in its HLO.

    compiled = jax.jit(lambda m, o: f(m, o)).lower(model, obs).compile()
    copies = weight_copies(compiled.as_text(), prefix="m.")   # "m" = the model argument's name
    sum(c.bytes for c in copies if c.kind == "slice")

Why: a stacked layer parameter (`[L, ...]`) indexed per layer, by an unrolled scan or inside a while
loop, is a `slice` / `dynamic-slice` of a parameter; when its consumer is a library GEMM (cuBLAS on the
GPU, Eigen / oneDNN on the CPU), XLA materialises the slice as a copy of the layer's weights on every
call (on an H100 these show up as `memcpy128` kernels). The audit reads the *optimised* HLO text
(`compiled.as_text()`), follows each operand of every pure data-movement instruction (copy, slice,
dynamic-slice, transpose, convert, or a loop fusion made only of those) back through bitcasts,
tuples, loop state and fusion parameters to an entry parameter, and reports the ones that reach a
model weight (an entry parameter whose `op_name` starts with `prefix`, which jit derives from the
argument's name).

Kinds: `slice` — the output has fewer elements than the weight (part of a stacked weight: what
unstacking removes); `layout` — as many elements as the weight (a transpose or dtype conversion of the
whole weight, which the backend's GEMM may need; CPU-specific for the q / o projections).
"""

from __future__ import annotations

import dataclasses
import math
import re

_DTYPE_BYTES = {
    "pred": 1,
    "s8": 1,
    "u8": 1,
    "s16": 2,
    "u16": 2,
    "f16": 2,
    "bf16": 2,
    "s32": 4,
    "u32": 4,
    "f32": 4,
    "s64": 8,
    "u64": 8,
    "f64": 8,
}
_MOVE = {"copy", "slice", "dynamic-slice", "transpose", "convert", "reshape", "bitcast"}
_FUSED_OK = _MOVE | {"parameter", "constant", "bitcast", "broadcast", "concatenate", "tuple"}
_THROUGH = {"bitcast", "copy", "reshape"}  # value-preserving: these of a whole weight still "are" the weight
_HEADER = re.compile(r"^(ENTRY )?%?([\w.\-]+) \(.*\) -> .* \{$")
_SHAPE = re.compile(r"^([a-z]+\d*)\[([\d,]*)\]")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Instr:
    name: str
    shape: str
    opcode: str
    operands: tuple[str, ...]
    attrs: str


@dataclasses.dataclass(frozen=True, kw_only=True)
class WeightCopy:
    computation: str
    instruction: str
    opcode: str  # the HLO opcode (for a fusion: "fusion:" + the fused ops)
    weight: str  # the parameter's op_name, e.g. "m.llm.blocks.streams[0].mlp.gating"
    kind: str  # "slice" (part of the weight) or "layout" (the whole weight, rearranged)
    bytes: int  # bytes written by the instruction
    in_loop: bool  # inside a while body: runs once per iteration


def shape_bytes(shape: str) -> int:
    """Bytes of an array shape such as `f32[4,64]{1,0}`; 0 for tuples and tokens."""
    m = _SHAPE.match(shape)
    if not m or m.group(1) not in _DTYPE_BYTES:
        return 0
    dims = [int(d) for d in m.group(2).split(",") if d]
    return _DTYPE_BYTES[m.group(1)] * math.prod(dims)


def _elements(shape: str) -> int:
    m = _SHAPE.match(shape)
    return 0 if not m else math.prod(int(d) for d in m.group(2).split(",") if d)


def _closing(s: str, start: int) -> int:
    """Index of the parenthesis closing the one at `start`."""
    depth = 0
    for i in range(start, len(s)):
        if s[i] == "(":
            depth += 1
        elif s[i] == ")":
            depth -= 1
            if depth == 0:
                return i
    raise ValueError(f"unbalanced parentheses in HLO line: {s[:200]!r}")


def _parse_instr(line: str) -> Instr | None:
    line = line.strip()
    if line.startswith("ROOT "):
        line = line[5:]
    if " = " not in line:
        return None
    name, rest = line.split(" = ", 1)
    if rest.startswith("("):  # tuple shape
        end = _closing(rest, 0)
        shape, rest = rest[: end + 1], rest[end + 1 :].lstrip()
    else:
        shape, _, rest = rest.partition(" ")
    paren = rest.find("(")
    if paren <= 0:
        return None
    opcode = rest[:paren]
    close = _closing(rest, paren)
    operands = tuple(
        tok.strip().split(" ")[-1].lstrip("%") for tok in rest[paren + 1 : close].split(",") if tok.strip()
    )
    attrs = rest[close + 1 :]
    return Instr(name=name.lstrip("%"), shape=shape, opcode=opcode, operands=operands, attrs=attrs)


def parse(hlo_text: str) -> tuple[dict[str, dict[str, Instr]], str]:
    """{computation: {instruction: Instr}} and the entry computation's name."""
    comps: dict[str, dict[str, Instr]] = {}
    entry, current = "", None
    for line in hlo_text.splitlines():
        h = _HEADER.match(line)
        if h:
            current = h.group(2)
            comps[current] = {}
            if h.group(1):
                entry = current
            continue
        if line.startswith("}"):
            current = None
            continue
        if current is not None:
            ins = _parse_instr(line)
            if ins is not None:
                comps[current][ins.name] = ins
    if not entry:
        raise ValueError("hlo_text: no ENTRY computation found (expected `compiled.as_text()`)")
    return comps, entry


def _attr(ins: Instr, key: str) -> str | None:
    m = re.search(rf"\b{key}=%?([\w.\-]+)", ins.attrs)
    return None if m is None else m.group(1)


def weight_copies(hlo_text: str, prefix: str = "m.") -> list[WeightCopy]:
    """Every pure data-movement instruction whose input is (a view of) a model weight; see the module doc."""
    comps, entry = parse(hlo_text)
    # Who calls each computation: (caller computation, calling instruction).
    callers: dict[str, tuple[str, Instr]] = {}
    for cname, instrs in comps.items():
        for ins in instrs.values():
            for key in ("calls", "body", "condition", "to_apply"):
                callee = _attr(ins, key)
                if callee is not None and callee not in callers:
                    callers[callee] = (cname, ins)
    loop_bodies = {c for c, (_, ins) in callers.items() if ins.opcode == "while"}

    def in_loop(cname: str) -> bool:
        while cname in callers:
            if cname in loop_bodies:
                return True
            cname = callers[cname][0]
        return False

    memo: dict[tuple[str, str, int | None], str | None] = {}

    def origin(cname: str, name: str, index: int | None = None, depth: int = 0) -> str | None:
        """The weight that value `name` (tuple element `index`) of computation `cname` is a view of."""
        key = (cname, name, index)
        if key in memo:
            return memo[key]
        memo[key] = None  # cycles (loop state) resolve to "not a weight"
        ins = comps[cname].get(name)
        out = None
        if ins is None or depth > 200:
            out = None
        elif ins.opcode == "parameter":
            m = re.search(r"op_name=\"([^\"]+)\"", ins.attrs)
            if cname == entry:
                out = m.group(1) if (m and index is None and m.group(1).startswith(prefix)) else None
            elif cname in callers:
                caller, call = callers[cname]
                pnum = _param_number(ins)
                if call.opcode == "while":
                    # The loop state: follow its initial value (weights pass through unchanged).
                    out = origin(caller, call.operands[0], index, depth + 1)
                elif pnum is not None and pnum < len(call.operands):
                    out = origin(caller, call.operands[pnum], index, depth + 1)
        elif ins.opcode == "get-tuple-element":
            i = int(_attr(ins, "index") or 0)
            out = origin(cname, ins.operands[0], i, depth + 1) if index is None else None
        elif ins.opcode == "tuple" and index is not None:
            out = origin(cname, ins.operands[index], None, depth + 1) if index < len(ins.operands) else None
        elif ins.opcode in _THROUGH and index is None and ins.operands:
            src = origin(cname, ins.operands[0], None, depth + 1)
            out = src if src is not None and _elements(ins.shape) == _weight_elements.get(src) else None
        memo[key] = out
        return out

    _weight_elements: dict[str, int] = {}
    for ins in comps[entry].values():
        if ins.opcode == "parameter":
            m = re.search(r"op_name=\"([^\"]+)\"", ins.attrs)
            if m and m.group(1).startswith(prefix):
                _weight_elements[m.group(1)] = _elements(ins.shape)

    found: list[WeightCopy] = []
    for cname, instrs in comps.items():
        if cname in callers and callers[cname][1].opcode == "fusion":
            continue  # inside a fusion: judged as the fusion, from its caller
        for ins in instrs.values():
            if ins.opcode == "fusion":
                fused = comps.get(_attr(ins, "calls") or "", {})
                ops = {f.opcode for f in fused.values()}
                if not fused or not ops <= _FUSED_OK or not ops & _MOVE:
                    continue
                label = "fusion:" + "+".join(sorted(ops - {"parameter", "constant", "tuple"}))
            elif ins.opcode in _MOVE - {"bitcast", "reshape"}:
                label = ins.opcode
            else:
                continue
            nbytes = shape_bytes(ins.shape)
            if nbytes == 0:
                continue
            for op in ins.operands:
                w = origin(cname, op)
                if w is None:
                    continue
                kind = "slice" if _elements(ins.shape) < _weight_elements[w] else "layout"
                found.append(
                    WeightCopy(
                        computation=cname,
                        instruction=ins.name,
                        opcode=label,
                        weight=w,
                        kind=kind,
                        bytes=nbytes,
                        in_loop=in_loop(cname),
                    )
                )
                break
    return found


def _param_number(ins: Instr) -> int | None:
    m = re.match(r"\s*(\d+)", ",".join(ins.operands))
    return None if m is None else int(m.group(1))


def summary(copies: list[WeightCopy]) -> dict[str, dict[str, float]]:
    """Count and bytes per kind, split into straight-line code and loop bodies (per iteration)."""
    out: dict[str, dict[str, float]] = {}
    for c in copies:
        key = f"{c.kind}{'_in_loop' if c.in_loop else ''}"
        d = out.setdefault(key, {"count": 0, "bytes": 0})
        d["count"] += 1
        d["bytes"] += c.bytes
    return out
