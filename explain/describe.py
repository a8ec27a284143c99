"""The wording of explanations, shared by the text, markdown and html renderers (plain strings, unescaped)."""

from __future__ import annotations

from .model import DecisionExplanation, Explanation, Observation, Option, StepExplanation


def cell(c) -> str:
    return "-" if c is None else f"({c[0]}, {c[1]})"


def num(x, signed: bool = True, digits: int = 3) -> str:
    if x is None:
        return "n/a"
    return f"{x:+.{digits}f}" if signed else f"{x:.{digits}f}"


def amount(x) -> str:
    s = f"{x:+.2f}"
    return s[:-3] if s.endswith(".00") else s


def path(term, sep: str = " ⊑ ") -> str:
    return term.path_text(sep) if term is not None else "?"


def header(ex: Explanation) -> list[str]:
    r, e = ex.run, ex.episode
    how = f" ({r.chosen_as})" if r.chosen_as else ""
    outcome = "every prey captured" if e.success else "no capture within the step limit"
    lines = [
        f"run {r.name}{how}",
        f"episode {e.number} of {e.n_episodes} ({e.kind} episode, epoch {e.epoch}); "
        f"grid {e.shape[0]}x{e.shape[1]}; "
        f"{e.steps_taken} steps; {outcome}; score {e.score:.2f}",
        f"predators {', '.join(e.predators)}; prey {', '.join(e.prey) or 'none'}"
        + (f"; network {r.network}" if r.network else ""),
    ]
    if r.ontology_note:
        lines.append(r.ontology_note)
    if ex.summary == "highlights":
        lines.append(
            f"highlights: the {len(ex.steps)} most important step{'s' if len(ex.steps) != 1 else ''} "
            "(importance = max Q - min Q over a predator's legal actions; "
            "the step's is its predators' largest)"
        )
    if ex.agent:
        lines.append(f"showing {ex.agent} only")
    lines += ex.notes
    return lines


def step_title(s: StepExplanation) -> str:
    t = f"step {s.t}"
    if s.rank is not None:
        scored = [d for d in s.decisions if d.importance is not None]
        who = f", {max(scored, key=lambda d: d.importance).agent}'s" if len(scored) > 1 else ""
        t = f"#{s.rank}: {t} (importance {num(s.importance, signed=False)}{who})"
    return t


def step_state(s: StepExplanation) -> str:
    preds = ", ".join(f"{n} {cell(c)}" for n, c in s.predators.items())
    prey = ", ".join(f"{n} {cell(c)}" for n, c in s.prey.items()) or "none alive"
    sal = ", ".join(cell(c) + marked(s.marked_by.get(tuple(c)), s) for c in s.salient) if s.salient else "none"
    return f"predators {preds}; prey {prey}; salient cells {sal}"


def marked(by, step: StepExplanation | None = None) -> str:
    """ " marked by person-1 (412 ms after this step was shown)" for a recorded mark; "" for none. A click
    takes effect at the next step the trainer asks for guidance, which at full speed can be later than
    the step the person saw (run:shownStep): then that step is named ("clicked 412 ms after step 3 was
    shown", "... step 97 of episode 11 ...")."""
    if not by or not by[0]:
        return ""
    who, latency, shown = (*by, None)[:3]
    if latency is None:
        return f" marked by {who}"
    if shown is None or step is None:
        return f" marked by {who} ({latency:.0f} ms after the step shown on the page)"
    episode, t = shown
    if t == step.t and episode == step.episode:
        return f" marked by {who} ({latency:.0f} ms after this step was shown)"
    where = f"step {t}" + (f" of episode {episode}" if episode != step.episode else "")
    return f" marked by {who} (clicked {latency:.0f} ms after {where} was shown)"


def captures(s: StepExplanation) -> str:
    if not s.captures:
        return ""
    return "; ".join(
        f"{c.prey} captured at {cell(c.cell)} (pu:CapturedPrey: no empty neighbouring cell)" for c in s.captures
    )


def position(d: DecisionExplanation) -> str:
    edge = ""
    if d.edges:
        edge = f", on the grid's {' and '.join(d.edges)} edge{'s' if len(d.edges) > 1 else ''}"
    return f"{d.agent} stood on {cell(d.cell)} (its st:SelfLocation, a st:GridCell{edge})"


def bearing(o: Observation) -> str:
    if o.cell is None:
        return "position not recorded"
    if not o.direction:
        return "on the same cell"
    cells = f"{o.distance} cell{'s' if o.distance != 1 else ''} {o.direction_label}"
    if o.d_rows and o.d_cols:
        ns = f"{abs(o.d_rows)} {'north' if o.d_rows < 0 else 'south'}"
        ew = f"{abs(o.d_cols)} {'west' if o.d_cols < 0 else 'east'}"
        cells += f" ({ns}, {ew})"
    return cells


def observation(o: Observation) -> str:
    att = f"; attention {num(o.attention, signed=False)}" if o.attention is not None else ""
    return f"{o.name} ({o.entity_class.qname}) at {cell(o.cell)}: {bearing(o)}{att}"


def rule_text(r) -> str:
    return f"{r.fact} — rule {path(r.rule)}"


def illegal(o: Option) -> str:
    if not o.reasons:
        return f"{o.action.name} is illegal (recorded pu:IllegalOption, no rule recorded)"
    return f"{o.action.name} is illegal: " + "; and ".join(rule_text(r) for r in o.reasons)


def option_line(o: Option, chosen: bool) -> str:
    status = "legal" if o.legal else "illegal"
    why = ""
    if not o.legal:
        why = "  blocked by " + (", ".join(r.rule.name for r in o.reasons) or "no recorded rule")
    mark = "  <- chosen" if chosen else ""
    return f"{o.action.name:<6} {status:<7} Q {num(o.q)}{mark}{why}"


def choice(d: DecisionExplanation) -> str:
    if d.drawn:  # run:explorationDraw: the action was drawn at random, instead of taken greedily
        how = (
            "an exploration draw: drawn at random, not the greedy action"
            if d.explored
            else "an exploration draw, which landed on the greedy action"
        )
    elif d.explored:  # run:explored without a recorded draw (a run recorded before draws were)
        how = "an exploratory choice: not the greedy action"
    else:
        how = "greedy: the highest Q of the legal actions"
    s = f"chose {path(d.chosen)} ({how})"
    if not d.chosen_legal:
        s += (
            " — an illegal action, carried out as a stay"
            if any(o.legal for o in d.options)
            else " — it had no legal action left"
        )
    if d.q is not None:
        s += f"; Q {num(d.q)}"
    if d.margin is not None:
        s += f", margin {num(d.margin)} over {d.runner_up} ({num(d.runner_up_q)})"
    elif d.q is not None and d.runner_up is None:
        s += ", the only legal action"
    if d.explored and d.greedy and d.greedy != d.chosen.name:
        s += f"; the policy's choice would have been {d.greedy}"
    return s


def attention(d: DecisionExplanation) -> str:
    if not d.attention:
        return "no attention weights (the network is not the knowledge attention network)"
    return ", ".join(f"{o.name} {num(o.attention, signed=False)} ({o.entity_class.qname})" for o in d.attention)


def guidance(d: DecisionExplanation) -> str:
    if not d.guidance:
        return "no salient cell at this step"
    if d.toward is not None:
        g = next(g for g in d.guidance if g.cell == d.toward)
        return (
            f"moved toward the salient cell {cell(g.cell)} (st:SalientCell{', marked by ' + g.by if g.by else ''}): "
            f"{g.distance_before} -> {g.distance_after} cells"
        )
    return (
        "salient cell"
        + ("s " if len(d.guidance) > 1 else " ")
        + ", ".join(
            f"{cell(g.cell)} ({g.distance_before} -> {g.distance_after} cells{', marked by ' + g.by if g.by else ''})"
            for g in d.guidance
        )
        + ": not approached"
    )


def reward(d: DecisionExplanation) -> str:
    s = f"reward {amount(d.reward)}"
    if d.reward_parts:
        s += " = " + " + ".join(f"{p.component.label} {amount(p.value)}" for p in d.reward_parts)
    return s
