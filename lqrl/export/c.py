"""The policy as one C99 source file with no dependency beyond libm (`lqrl export --format c`).

The file defines

    double lqrl_policy(const double x[3]);                     // u [m/s^2] at (z, v_r, v_e)
    void lqrl_policy_batch(const double *x, double *u, long n); // n states, row-major [n][3]

computing the form of `lqrl.export.form` in double precision, every coefficient written with
17 significant digits (a float64 read back exactly). No allocation, no globals that change, no
I/O: what an embedded controller's build can take as it is (`cc -O2 -c policy.c`, link -lm).
"""

from __future__ import annotations

from collections.abc import Sequence

from lqrl.export.form import MLPForm, PolicyForm, QuantumForm

__all__ = ["to_c"]


def _num(v: float) -> str:
    return f"{v:.17g}"


def _array(name: str, values: Sequence[float]) -> str:
    body = ", ".join(_num(v) for v in values)
    return f"static const double {name}[{len(values)}] = {{{body}}};\n"


def _matrix(name: str, rows: Sequence[Sequence[float]]) -> str:
    body = ",\n    ".join("{" + ", ".join(_num(v) for v in row) + "}" for row in rows)
    return f"static const double {name}[{len(rows)}][{len(rows[0])}] = {{\n    {body}}};\n"


def _head(form: PolicyForm) -> str:
    h = form.head
    half_span = 0.5 * (h.u_max - h.u_min)
    return (
        f"    double u = {_num(h.u_min)} + ({_num(1.0 + h.overshoot)} * tanh(pre) + 1.0)"
        f" * {_num(half_span)};\n"
        f"    if (u < {_num(h.u_min)}) u = {_num(h.u_min)};\n"
        f"    if (u > {_num(h.u_max)}) u = {_num(h.u_max)};\n"
        "    return u;\n"
    )


def _quantum(form: QuantumForm) -> tuple[str, str]:
    k = len(form.amplitudes)
    tables = (
        _array("SCALE", form.input_scale)
        + _matrix("FREQ", form.frequencies)
        + _array("AMP", form.amplitudes)
        + _array("PHASE", form.phases)
    )
    body = (
        "    const double t0 = tanh(x[0] / SCALE[0]), t1 = tanh(x[1] / SCALE[1]),"
        " t2 = tanh(x[2] / SCALE[2]);\n"
        "    double q = 0.0;\n"
        f"    for (int j = 0; j < {k}; ++j)\n"
        "        q += AMP[j] * cos(t0 * FREQ[0][j] + t1 * FREQ[1][j] + t2 * FREQ[2][j]"
        " + PHASE[j]);\n"
        f"    const double pre = {_num(form.s)} * q + {_num(form.b)};\n"
    )
    return tables, body


def _mlp(form: MLPForm) -> tuple[str, str]:
    tables = _array("SCALE", form.input_scale)
    widths = [len(form.input_scale)] + [len(b) for b in form.biases]
    body = "    double h0[3];\n    for (int i = 0; i < 3; ++i) h0[i] = x[i] / SCALE[i];\n"
    for k, (w, c) in enumerate(zip(form.weights, form.biases, strict=True)):
        tables += _matrix(f"W{k}", w) + _array(f"B{k}", c)
        out, inp = widths[k + 1], widths[k]
        act = "tanh(s)" if k < len(form.weights) - 1 else "s"
        body += (
            f"    double h{k + 1}[{out}];\n"
            f"    for (int o = 0; o < {out}; ++o) {{\n"
            f"        double s = B{k}[o];\n"
            f"        for (int i = 0; i < {inp}; ++i) s += W{k}[o][i] * h{k}[i];\n"
            f"        h{k + 1}[o] = {act};\n"
            "    }\n"
        )
    body += f"    const double pre = h{len(form.weights)}[0];\n"
    return tables, body


def to_c(form: PolicyForm, source: str = "") -> str:
    """The C file of a policy form (module docstring); `source` names where it came from in
    the file's header comment."""
    tables, body = _quantum(form) if isinstance(form, QuantumForm) else _mlp(form)
    what = (
        "quantum policy (eq. 14-15, the circuit's closed form)"
        if form.kind == "quantum"
        else ("MLP policy (eq. 15 head)")
    )
    return (
        f"/* lqrl {what}, exported by `lqrl export`{' from ' + source if source else ''}.\n"
        " * u [m/s^2] = lqrl_policy(x), x = (z [m], v_r [m/s], v_e [m/s]); C99, libm only.\n"
        " * The safety shield is not part of this function. */\n"
        "#include <math.h>\n\n"
        + tables
        + "\ndouble lqrl_policy(const double x[3]) {\n"
        + body
        + _head(form)
        + "}\n\n"
        "void lqrl_policy_batch(const double *x, double *u, long n) {\n"
        "    for (long i = 0; i < n; ++i) u[i] = lqrl_policy(x + 3 * i);\n"
        "}\n"
    )
