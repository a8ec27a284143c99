"""Markdown (CommonMark + GFM tables): a section per step, a subsection per predator decision."""

from __future__ import annotations

import re

from .. import describe as D

_SPECIAL = re.compile(r"([\\`*_{}\[\]<>#|~])")


def md(s) -> str:
    """Escape text for Markdown (also '<' and '>', so no raw HTML gets through)."""
    return _SPECIAL.sub(r"\\\1", str(s)).replace("\n", " ")


def code(s) -> str:
    s = str(s).replace("`", "'")
    return f"`{s}`"


def decision_md(d) -> list[str]:
    out = [f"### {md(d.agent)}", "", f"- **Where**: {md(D.position(d))}"]
    others = [o for o in d.observations if o.name != "self"]
    if others:
        out.append("- **Saw**:")
        out += [f"  - {md(D.observation(o))}" for o in others]
    out += ["", "| action | class path | legal | Q | why illegal |", "|---|---|---|---:|---|"]
    for o in d.options:
        name = md(o.action.name)
        if o.action.name == d.chosen.name:
            name = f"**{name}** (chosen)"
        why = "; ".join(md(D.rule_text(r)) for r in o.reasons) if not o.legal else ""
        if not o.legal and not o.reasons:
            why = "no rule recorded"
        out.append(f"| {name} | {md(D.path(o.action))} | {'yes' if o.legal else 'no'} | {md(D.num(o.q))} | {why} |")
    out += [
        "",
        f"- **Choice**: {md(D.choice(d))}",
        f"- **Attention**: {md(D.attention(d))}",
        f"- **Guidance**: {md(D.guidance(d))}",
        f"- **Outcome**: {md(d.moved)}; {md(D.reward(d))}",
        "",
    ]
    return out


def render(ex, **_options) -> str:
    r, e = ex.run, ex.episode
    out = [f"# Episode {e.number} of run {md(r.name)}", ""]
    out += [f"- {md(line)}" for line in D.header(ex)]
    for s in ex.steps:
        out += ["", f"## {md(D.step_title(s).capitalize())}", "", md(D.step_state(s)), ""]
        for d in s.decisions:
            out += decision_md(d)
        cap = D.captures(s)
        if cap:
            out += [f"**Capture**: {md(cap)}", ""]
    v = ex.verification
    if v is not None:
        from .text import verification_lines

        lines = verification_lines(v)
        out += ["", "## Verification", "", md(lines[0]), ""] + [f"- {md(x.strip())}" for x in lines[1:]]
    return "\n".join(out).rstrip() + "\n"
