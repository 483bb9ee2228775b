"""The policy as one C99 source file with no dependency beyond libm (`lqrl export --format c`).

The file defines

    double lqrl_policy(const double x[3]);                     // u [m/s^2] at (z, v_r, v_e)
    void lqrl_policy_batch(const double *x, double *u, long n); // n states, row-major [n][3]

and, with the robust shield (`lqrl.export.shield`), its memory `lqrl_shield_memory` (the last
N commands, the acceleration bound), `lqrl_shield` (the shielded command and the next bound)
and `lqrl_controller_step` (policy, shield, memory moved on), computing the form of
`lqrl.export.form` in double precision, every coefficient written with
17 significant digits (a float64 read back exactly). No allocation, no globals that change, no
I/O: what an embedded controller's build can take as it is (`cc -O2 -c policy.c`, link -lm).
"""

from __future__ import annotations

from collections.abc import Sequence

from lqrl.export.form import MLPForm, PolicyForm, QuantumForm
from lqrl.export.shield import ShieldForm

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


def _shield(f: ShieldForm) -> str:
    """The robust shield (`lqrl.export.shield`) in C, operation by operation as lqrl computes
    it (every product of constants folded as lqrl folds it in Python)."""
    n = f.queue
    count, rounds = f.refinements
    e_d, e_vr, e_ve = f.errors
    stop_lead, stop_final = f.dt * f.lead_decel, f.dt * -f.final_target
    tail = (
        "    if (v > 0.0 || BETA * a + (1.0 - BETA) * FINAL > 0.0)\n"
        f"        v = v + {_num(f.tau)} * fmax(a - FINAL, 0.0);\n"
        if f.tau > 0
        else ""
    )
    return (
        f"#define LQRL_SHIELD_QUEUE {n}\n"
        f"static const double ALPHA = {_num(f.alpha)}, BETA = {_num(f.beta)};\n"
        f"static const double FINAL = {_num(f.final_target)};\n\n"
        "/* The shield's memory: the last commands it issued (queue[0] the newest) and an upper\n"
        " * bound on the achieved acceleration [m/s^2]; zeros at an episode's start. */\n"
        "typedef struct {\n"
        f"    double queue[{max(n, 1)}];\n"
        "    double bound;\n"
        "} lqrl_shield_memory;\n\n"
        "static double lqrl_target(double w) {\n"
        f"    return w >= 0.0 ? fmin({_num(f.drive_gain)} * w, {_num(f.a_max)})\n"
        f"                    : fmax({_num(f.brake_gain)} * w, {_num(f.a_min)});\n"
        "}\n\n"
        "static double lqrl_stop(double v, double dt_decel, double half_dt_decel) {\n"
        "    v = fmax(v, 0.0);\n"
        "    const double m = floor(v / dt_decel);\n"
        f"    return {_num(f.dt)} * (m + 1.0) * (v - half_dt_decel * m) * (v > 0.0 ? 1.0 : 0.0);\n"
        "}\n\n"
        "/* Q_j = max(q_1..q_{N-j}) for j < N, -inf at j = N. */\n"
        f"static void lqrl_windows(const double *queue, double windows[{n + 1}]) {{\n"
        "    double running = -INFINITY;\n"
        f"    for (int k = 0; k < {n}; ++k) {{\n"
        "        running = fmax(running, queue[k]);\n"
        f"        windows[{n - 1} - k] = running;\n"
        "    }\n"
        f"    windows[{n}] = -INFINITY;\n"
        "}\n\n"
        "/* The worst-case gap left above d_min at the stop [m] for command c. */\n"
        "static double lqrl_margin(const double x[3], const double *targets, double c,\n"
        "                          double bound) {\n"
        f"    const double v_l = fmax(x[1] + x[2] - {_num(e_vr)} - {_num(e_ve)}, 0.0);\n"
        f"    const double gap = x[0] + {_num(f.d0)} + {_num(f.h)} * x[2];\n"
        f"    const double room = gap - {_num(e_d)}"
        f" + lqrl_stop(v_l, {_num(stop_lead)}, {_num(0.5 * f.dt * f.lead_decel)})"
        f" - {_num(f.d_min)};\n"
        f"    const double own = lqrl_target(c);\n"
        f"    double v = x[2] + {_num(e_ve)};\n"
        "    double a = fmax(bound, fmax(targets[0], own));\n"
        f"    double travel = {_num(f.dt)} * v;\n"
        f"    for (int j = 0; j <= {n}; ++j) {{\n"
        "        const double t_j = fmax(targets[j], own);\n"
        f"        if (j) travel = travel + {_num(f.dt)} * v;\n"
        f"        v = fmax(v + {_num(f.dt)} * (BETA * a + (1.0 - BETA) * t_j), 0.0);\n"
        "        a = ALPHA * a + (1.0 - ALPHA) * t_j;\n"
        "    }\n" + tail + f"    return room - travel - lqrl_stop(v, {_num(stop_final)},"
        f" {_num(0.5 * f.dt * -f.final_target)});\n"
        "}\n\n"
        "/* The shielded command [m/s^2] for the measured state x and the policy's command u\n"
        " * (clipped to [u_min, u_max] first), and the memory's next bound; *feasible is 0 where\n"
        " * even the emergency command fails the worst case. The memory is not changed. */\n"
        "double lqrl_shield(const double x[3], double u, const lqrl_shield_memory *m,\n"
        "                   double *next_bound, int *feasible) {\n"
        f"    double windows[{n + 1}], targets[{n + 1}];\n"
        "    lqrl_windows(m->queue, windows);\n"
        f"    for (int j = 0; j <= {n}; ++j)\n"
        f"        targets[j] = lqrl_target(fmax(windows[j], {_num(-f.ego_decel)}));\n"
        f"    u = fmin(fmax(u, {_num(f.u_min)}), {_num(f.u_max)});\n"
        "    double safe = u;\n"
        "    int ok = lqrl_margin(x, targets, u, m->bound) >= 0.0;\n"
        "    if (!ok) {\n"
        f"        const double low = {_num(-f.ego_decel)};\n"
        "        ok = lqrl_margin(x, targets, low, m->bound) >= 0.0;\n"
        "        double lo = low, hi = u;\n"
        f"        for (int r = 0; r < {rounds}; ++r) {{\n"
        f"            double candidates[{count}];\n"
        "            int passing = 0;\n"
        f"            for (int k = 0; k < {count}; ++k) {{\n"
        f"                candidates[k] = lo + (hi - lo) * ((double)(k + 1) / {count});\n"
        "                passing += lqrl_margin(x, targets, candidates[k], m->bound) >= 0.0;\n"
        "            }\n"
        "            const int index = passing - 1;\n"
        "            const double below = index >= 0 ? candidates[index] : lo;\n"
        f"            if (index + 1 < {count}) hi = candidates[index + 1];\n"
        "            lo = below;\n"
        "        }\n"
        "        safe = ok ? lo : low;\n"
        "    }\n"
        "    const double top = lqrl_target(fmax(windows[0], safe));\n"
        "    *next_bound = fmax(top, ALPHA * m->bound + (1.0 - ALPHA) * top);\n"
        "    if (feasible) *feasible = ok;\n"
        "    return safe;\n"
        "}\n\n"
        "/* One step of the deployed controller: the policy, the shield, and the memory moved on\n"
        " * (the issued command enters the queue). Returns the command [m/s^2]. */\n"
        "double lqrl_controller_step(const double x[3], lqrl_shield_memory *m) {\n"
        "    double next_bound;\n"
        "    const double u = lqrl_shield(x, lqrl_policy(x), m, &next_bound, 0);\n"
        f"    for (int k = {n - 1}; k > 0; --k) m->queue[k] = m->queue[k - 1];\n"
        + ("    m->queue[0] = u;\n" if n else "")
        + "    m->bound = next_bound;\n"
        "    return u;\n"
        "}\n"
    )


def to_c(form: PolicyForm, source: str = "", shield: ShieldForm | None = None) -> str:
    """The C file of a policy form (module docstring), with the robust shield's functions
    (`lqrl_shield`, `lqrl_controller_step`) where `shield` is given; `source` names where it
    came from in the file's header comment."""
    tables, body = _quantum(form) if isinstance(form, QuantumForm) else _mlp(form)
    what = (
        "quantum policy (eq. 14-15, the circuit's closed form)"
        if form.kind == "quantum"
        else ("MLP policy (eq. 15 head)")
    )
    return (
        f"/* lqrl {what}, exported by `lqrl export`{' from ' + source if source else ''}.\n"
        " * u [m/s^2] = lqrl_policy(x), x = (z [m], v_r [m/s], v_e [m/s]); C99, libm only.\n"
        + (
            " * The safety shield is not part of this file. */\n"
            if shield is None
            else " * With the robust safety shield: lqrl_shield, lqrl_controller_step. */\n"
        )
        + "#include <math.h>\n\n"
        + tables
        + "\ndouble lqrl_policy(const double x[3]) {\n"
        + body
        + _head(form)
        + "}\n\n"
        "void lqrl_policy_batch(const double *x, double *u, long n) {\n"
        "    for (long i = 0; i < n; ++i) u[i] = lqrl_policy(x + 3 * i);\n"
        "}\n" + ("" if shield is None else "\n" + _shield(shield))
    )
