"""HTML: one self-contained page (inline CSS and SVG, no scripts, no external assets).

Each step is drawn as an inline SVG grid (predators, live prey, salient cells, the chosen moves)
with the explanations of its decisions beside it. Every piece of recorded or ontology text goes
through `html.escape`, so a label like ``<script>`` shows as text.
"""

from __future__ import annotations

from html import escape

from .. import describe as D

PALETTE = ("#1f77b4", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f")

CSS = """
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",sans-serif;margin:1.5em;color:#222;background:#fafafa}
h1{font-size:1.4em;margin:0 0 .3em} h2{font-size:1.15em;margin:0 0 .4em} h3{font-size:1em;margin:.2em 0}
.meta{color:#555;margin:0 0 1em;padding:0;list-style:none} .meta li{margin:.1em 0}
section.step{display:flex;gap:1.5em;align-items:flex-start;background:#fff;border:1px solid #ddd;
border-radius:6px;padding:1em;margin:0 0 1.2em}
.grid{flex:0 0 auto} .grid svg{display:block} .state{color:#555;font-size:.9em;max-width:22em}
.decisions{flex:1 1 auto;display:flex;flex-wrap:wrap;gap:1em}
.decision{border-left:4px solid var(--c);padding:.2em .8em;min-width:26em;flex:1 1 26em}
table{border-collapse:collapse;margin:.4em 0} td,th{padding:.15em .5em;border-bottom:1px solid #eee;text-align:left;
vertical-align:top} th{font-weight:600;color:#444} td.q{text-align:right;font-variant-numeric:tabular-nums}
tr.illegal td{color:#999} tr.illegal td.why{color:#a33} tr.chosen td{font-weight:600;background:#f1f7ff}
ul{margin:.2em 0 .4em 1.1em;padding:0} .path{font-family:ui-monospace,monospace;font-size:.85em;white-space:nowrap}
.capture{color:#b00;font-weight:600} .verify{background:#fff;border:1px solid #ddd;border-radius:6px;padding:1em}
.ok{color:#080} .bad{color:#b00;font-weight:600}
"""


def esc(x) -> str:
    return escape(str(x), quote=True)


def svg_grid(ex, s) -> str:
    H, W = ex.episode.shape
    size = max(12, min(34, 340 // max(H, W, 1)))
    pad = 14
    w, h = W * size + 2 * pad, H * size + 2 * pad
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" role="img" '
        f'aria-label="{esc(f"grid at step {s.t}")}">'
    ]
    sal = {tuple(c) for c in s.salient}
    for r in range(H):
        for c in range(W):
            fill = "#fff3b0" if (r, c) in sal else "#ffffff"
            out.append(
                f'<rect x="{pad + c * size}" y="{pad + r * size}" width="{size}" height="{size}" '
                f'fill="{fill}" stroke="#ccc"/>'
            )
    for c in range(0, W, max(1, W // 10 or 1)):
        out.append(
            f'<text x="{pad + c * size + size / 2}" y="{pad - 3}" font-size="9" text-anchor="middle" '
            f'fill="#888">{c}</text>'
        )
    for r in range(0, H, max(1, H // 10 or 1)):
        out.append(
            f'<text x="{pad - 3}" y="{pad + r * size + size / 2 + 3}" font-size="9" text-anchor="end" '
            f'fill="#888">{r}</text>'
        )

    def centre(cell):
        return pad + cell[1] * size + size / 2, pad + cell[0] * size + size / 2

    captured = {c.prey for c in s.captures}
    for name, cell in s.prey.items():
        x, y = centre(cell)
        k = size * 0.36
        colour = "#b00" if name in captured else "#d62728"
        out.append(
            f'<polygon points="{x},{y - k} {x + k},{y} {x},{y + k} {x - k},{y}" fill="{colour}">'
            f"<title>{esc(name)} at {esc(D.cell(cell))}{' (captured)' if name in captured else ''}</title>"
            f"</polygon>"
        )
    index = {n: i for i, n in enumerate(ex.episode.predators)}
    moves = {d.agent: d for d in s.decisions}
    for name, cell in s.predators.items():
        colour = PALETTE[index.get(name, 0) % len(PALETTE)]
        x, y = centre(cell)
        d = moves.get(name)
        if d is not None and tuple(d.to_cell) != tuple(cell):
            x2, y2 = centre(d.to_cell)
            out.append(
                f'<line x1="{x}" y1="{y}" x2="{x + (x2 - x) * 0.8}" y2="{y + (y2 - y) * 0.8}" '
                f'stroke="{colour}" stroke-width="2.5" stroke-linecap="round"/>'
            )
        label = name.rsplit("_", 1)[-1] if "_" in name else name[:2]
        faded = "" if d is not None or not s.decisions else ' opacity="0.45"'  # not the --agent shown
        out.append(
            f'<circle cx="{x}" cy="{y}" r="{size * 0.33}" fill="{colour}"{faded}>'
            f"<title>{esc(name)} at {esc(D.cell(cell))}</title></circle>"
        )
        out.append(
            f'<text x="{x}" y="{y + 3.5}" font-size="{max(8, int(size * 0.36))}" text-anchor="middle" '
            f'fill="#fff">{esc(label[:3])}</text>'
        )
    out.append("</svg>")
    return "".join(out)


def decision_html(ex, d) -> str:
    colour = (
        PALETTE[ex.episode.predators.index(d.agent) % len(PALETTE)] if d.agent in ex.episode.predators else PALETTE[0]
    )
    out = [f'<div class="decision" style="--c:{colour}"><h3>{esc(d.agent)}</h3>', f"<p>{esc(D.position(d))}</p>"]
    others = [o for o in d.observations if o.name != "self"]
    if others:
        out.append("<p>saw:</p><ul>" + "".join(f"<li>{esc(D.observation(o))}</li>" for o in others) + "</ul>")
    out.append("<table><tr><th>action</th><th>class path</th><th>legal</th><th>Q</th><th>why illegal</th></tr>")
    for o in d.options:
        cls = "chosen" if o.action.name == d.chosen.name else ("illegal" if not o.legal else "")
        why = "; ".join(D.rule_text(r) for r in o.reasons) if not o.legal else ""
        if not o.legal and not o.reasons:
            why = "no rule recorded"
        out.append(
            f'<tr class="{cls}"><td>{esc(o.action.name)}</td><td class="path">{esc(D.path(o.action))}</td>'
            f'<td>{"yes" if o.legal else "no"}</td><td class="q">{esc(D.num(o.q))}</td>'
            f'<td class="why">{esc(why)}</td></tr>'
        )
    out.append("</table><ul>")
    out.append(f"<li><b>choice</b>: {esc(D.choice(d))}</li>")
    out.append(f"<li><b>attention</b>: {esc(D.attention(d))}</li>")
    out.append(f"<li><b>guidance</b>: {esc(D.guidance(d))}</li>")
    out.append(f"<li><b>outcome</b>: {esc(d.moved)}; {esc(D.reward(d))}</li>")
    out.append("</ul></div>")
    return "".join(out)


def step_html(ex, s) -> str:
    out = [
        f'<section class="step" id="t{int(s.t)}"><div class="grid"><h2>{esc(D.step_title(s))}</h2>',
        svg_grid(ex, s),
        f'<p class="state">{esc(D.step_state(s))}</p>',
    ]
    cap = D.captures(s)
    if cap:
        out.append(f'<p class="capture">{esc(cap)}</p>')
    out.append('</div><div class="decisions">')
    out += [decision_html(ex, d) for d in s.decisions]
    out.append("</div></section>")
    return "".join(out)


def verification_html(v) -> str:
    if v is None:
        return ""
    from .text import verification_lines

    lines = verification_lines(v)
    cls = "ok" if v.agrees else "bad"
    return (
        f'<div class="verify"><h2 class="{cls}">{esc(lines[0])}</h2><ul>'
        + "".join(f"<li>{esc(x.strip())}</li>" for x in lines[1:])
        + "</ul></div>"
    )


def render(ex, **_options) -> str:
    r, e = ex.run, ex.episode
    title = f"kbs explain: run {r.name}, episode {e.number}"
    parts = [
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{esc(title)}</title><style>{CSS}</style></head><body>",
        f"<h1>{esc(title)}</h1>",
        '<ul class="meta">' + "".join(f"<li>{esc(x)}</li>" for x in D.header(ex)) + "</ul>",
    ]
    parts += [step_html(ex, s) for s in ex.steps]
    parts.append(verification_html(ex.verification))
    parts.append("</body></html>\n")
    return "\n".join(parts)
