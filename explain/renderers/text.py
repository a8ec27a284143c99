"""Plain text: one block per step, one indented block per predator decision."""

from __future__ import annotations

from .. import describe as D


def decision_lines(d, indent: str = "  ") -> list[str]:
    i2 = indent * 2
    out = [f"{indent}{D.position(d)}"]
    others = [o for o in d.observations if o.name != "self"]
    if others:
        out.append(f"{i2}saw:")
        out += [f"{i2}  {D.observation(o)}" for o in others]
    out.append(f"{i2}options (one pu:Option per action of the action ontology):")
    for o in d.options:
        out.append(f"{i2}  {D.option_line(o, o.action.name == d.chosen.name)}")
    for o in d.illegal:
        out.append(f"{i2}why {D.illegal(o)}")
    out.append(f"{i2}{D.choice(d)}")
    out.append(f"{i2}attention: {D.attention(d)}")
    out.append(f"{i2}guidance: {D.guidance(d)}")
    out.append(f"{i2}outcome: {d.moved}; {D.reward(d)}")
    return out


def step_lines(s) -> list[str]:
    out = [D.step_title(s), f"  {D.step_state(s)}"]
    for d in s.decisions:
        out += decision_lines(d)
    cap = D.captures(s)
    if cap:
        out.append(f"  capture: {cap}")
    return out


def verification_lines(v) -> list[str]:
    if v is None:
        return []
    verdict = "agree" if v.agrees else "DISAGREE"
    out = [
        f"verify (HermiT, {v.seconds:.1f} s): step {v.step}: the reasoner's legal actions and the recorded ones "
        f"{verdict}"
    ]
    for a in v.per_agent:
        mark = "ok" if a["agrees"] else "MISMATCH"
        out.append(
            f"  {a['agent']}: recorded legal {{{', '.join(a['recorded'])}}}, HermiT {{{', '.join(a['hermit'])}}}"
            f" — {mark}"
        )
        for act, rules in a.get("hermit_rules", {}).items():
            rec = a.get("recorded_rules", {}).get(act, [])
            same = "" if sorted(rec) == sorted(rules) else f" (recorded: {', '.join(rec) or 'none'})"
            out.append(f"    {act}: {', '.join(rules)}{same}")
    if v.note:
        out.append(f"  {v.note}")
    return out


def render(ex, **_options) -> str:
    out = D.header(ex)
    for s in ex.steps:
        out.append("")
        out += step_lines(s)
    if ex.verification is not None:
        out.append("")
        out += verification_lines(ex.verification)
    return "\n".join(out) + "\n"
