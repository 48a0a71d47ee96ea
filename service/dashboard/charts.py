"""Inline SVG charts: the success heatmap, parameters over stages, adapter links, act sparklines.

Drawn on the server as plain SVG (no scripts, no fonts, nothing fetched), every label escaped."""

from __future__ import annotations

from collections.abc import Sequence

from markupsafe import Markup, escape

from service.dashboard.view import AdapterView, LinkView, StageView, SuccessMatrix

# Viridis stops: readable for colour-blind people and in greyscale.
_SCALE = (
    (0.0, (68, 1, 84)),
    (0.25, (59, 82, 139)),
    (0.5, (33, 145, 140)),
    (0.75, (94, 201, 98)),
    (1.0, (253, 231, 37)),
)
FONT = 'font-family="system-ui, sans-serif"'


def colour(value: float) -> str:
    """The heatmap colour of a success rate in 0..1."""
    value = min(max(value, 0.0), 1.0)
    for (low, c0), (high, c1) in zip(_SCALE, _SCALE[1:], strict=False):
        if value <= high:
            t = (value - low) / (high - low)
            r, g, b = (round(a + (b - a) * t) for a, b in zip(c0, c1, strict=True))
            return f"#{r:02x}{g:02x}{b:02x}"
    return "#fde725"


def count(n: float) -> str:
    """1234 -> 1.2k, 2500000 -> 2.5M."""
    for size, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(n) >= size:
            return f"{n / size:.1f}{suffix}"
    return f"{n:.0f}"


def _clip(text: str, width: int) -> str:
    return text if len(text) <= width else text[: width - 1] + "…"


def heatmap(matrix: SuccessMatrix) -> Markup:
    """r[n][m] as a grid: rows are tasks in learning order, columns the stage after which they ran
    (rows and columns ``matrix.first``..``matrix.size``: one page of a long life)."""
    first = matrix.first
    size = matrix.size - first + 1
    cell_w, cell_h, left, top = 64, 38, 230, 46
    width, height = max(left + cell_w * size + 10, left + 250), top + cell_h * size + 36
    parts = [
        f'<svg id="success-heatmap" class="chart" xmlns="http://www.w3.org/2000/svg" role="img" '
        f'viewBox="0 0 {width} {height}" width="{width}" height="{height}" {FONT} '
        f'aria-label="success rate of each task (rows) after each stage (columns)">',
        f'<text x="{left + cell_w * size / 2}" y="14" text-anchor="middle" font-size="12" fill="#555">'
        "evaluated after stage</text>",
    ]
    for m in range(first, matrix.size + 1):
        x = left + cell_w * (m - first) + cell_w / 2
        parts.append(f'<text x="{x}" y="{top - 10}" text-anchor="middle" font-size="13">{m}</text>')
    for n in range(first, matrix.size + 1):
        y = top + cell_h * (n - first)
        label = f"{n}. {matrix.tasks.get(n, '')}"
        parts.append(
            f'<text x="{left - 8}" y="{y + cell_h / 2 + 4}" text-anchor="end" font-size="13">'
            f"{escape(_clip(label, 30))}<title>{escape(label)}</title></text>"
        )
        for m in range(first, matrix.size + 1):
            x = left + cell_w * (m - first)
            cell = matrix.cells.get((n, m))
            if cell is None:
                why = "not learned yet" if m < n else "not evaluated"
                fill, stroke = ("#f1f1f1", "none") if m < n else ("#ffffff", "#bbb")
                parts.append(
                    f'<g class="cell empty"><rect x="{x + 1}" y="{y + 1}" width="{cell_w - 2}" '
                    f'height="{cell_h - 2}" fill="{fill}" stroke="{stroke}" stroke-dasharray="3 3"/>'
                    f"<title>task {n} after stage {m}: {why}</title></g>"
                )
                continue
            rate, rollouts = cell
            ink = "#000" if rate >= 0.6 else "#fff"
            parts.append(
                f'<g class="cell" data-task="{n}" data-stage="{m}" data-success="{rate:.4f}">'
                f'<rect x="{x + 1}" y="{y + 1}" width="{cell_w - 2}" height="{cell_h - 2}" rx="3" '
                f'fill="{colour(rate)}"/>'
                f'<text x="{x + cell_w / 2}" y="{y + cell_h / 2 + 5}" text-anchor="middle" font-size="14" '
                f'font-weight="600" fill="{ink}">{rate * 100:.0f}%</text>'
                f"<title>task {n} ({escape(matrix.tasks.get(n, ''))}) after stage {m}: "
                f"{rate * 100:.1f}% of {rollouts} rollouts</title></g>"
            )
    legend_y = top + cell_h * size + 14
    for i in range(11):
        parts.append(
            f'<rect x="{left + i * 14}" y="{legend_y}" width="14" height="10" fill="{colour(i / 10)}"/>'
        )
    parts.append(
        f'<text x="{left - 6}" y="{legend_y + 9}" text-anchor="end" font-size="11" fill="#555">0%</text>'
        f'<text x="{left + 160}" y="{legend_y + 9}" font-size="11" fill="#555">100% success</text></svg>'
    )
    return Markup("".join(parts))


def parameters(stages: Sequence[StageView]) -> Markup:
    """Parameters each ready stage added (adapters and discriminators stacked) and the running total."""
    ready = [s for s in stages if s.adapter_parameters is not None]
    if not ready:
        return Markup("")
    width, height, left, bottom, top = 620, 230, 64, 34, 24
    plot_h = height - top - bottom
    totals, running = [], 0
    for stage in ready:
        running += (stage.adapter_parameters or 0) + (stage.discriminator_parameters or 0)
        totals.append(running)
    peak = max(totals) or 1
    step = (width - left - 20) / len(ready)
    bar = min(step * 0.6, 60)

    def y(value: float) -> float:
        return top + plot_h * (1 - value / peak)

    parts = [
        f'<svg id="parameters-chart" class="chart" xmlns="http://www.w3.org/2000/svg" role="img" '
        f'viewBox="0 0 {width} {height}" width="{width}" height="{height}" {FONT} '
        'aria-label="parameters added per stage and in total">',
        f'<line x1="{left}" y1="{top + plot_h}" x2="{width - 10}" y2="{top + plot_h}" stroke="#999"/>',
    ]
    for tick in (0.0, 0.5, 1.0):
        parts.append(
            f'<text x="{left - 6}" y="{y(peak * tick) + 4}" text-anchor="end" font-size="11" fill="#555">'
            f"{count(peak * tick)}</text>"
            f'<line x1="{left}" y1="{y(peak * tick)}" x2="{width - 10}" y2="{y(peak * tick)}" '
            'stroke="#eee"/>'
        )
    points = []
    for i, stage in enumerate(ready):
        cx = left + step * (i + 0.5)
        adapters, discriminators = stage.adapter_parameters or 0, stage.discriminator_parameters or 0
        parts.append(
            f'<g class="bar" data-stage="{stage.index}">'
            f'<rect x="{cx - bar / 2}" y="{y(adapters)}" width="{bar}" height="{top + plot_h - y(adapters)}" '
            f'fill="#3b528b"/>'
            f'<rect x="{cx - bar / 2}" y="{y(adapters + discriminators)}" width="{bar}" '
            f'height="{y(adapters) - y(adapters + discriminators)}" fill="#5ec962"/>'
            f"<title>stage {stage.index}: {adapters:,} adapter + {discriminators:,} discriminator "
            f"parameters; {totals[i]:,} added in all so far</title></g>"
            f'<text x="{cx}" y="{height - bottom + 16}" text-anchor="middle" font-size="12">'
            f"stage {stage.index}</text>"
        )
        points.append(f"{cx:.1f},{y(totals[i]):.1f}")
    parts.append(f'<polyline points="{" ".join(points)}" fill="none" stroke="#e07b00" stroke-width="2"/>')
    parts.extend(
        f'<circle cx="{p.split(",")[0]}" cy="{p.split(",")[1]}" r="3.5" fill="#e07b00"/>' for p in points
    )
    parts.append(
        f'<rect x="{left}" y="4" width="10" height="10" fill="#3b528b"/>'
        f'<text x="{left + 14}" y="13" font-size="11">adapters</text>'
        f'<rect x="{left + 84}" y="4" width="10" height="10" fill="#5ec962"/>'
        f'<text x="{left + 98}" y="13" font-size="11">discriminators</text>'
        f'<line x1="{left + 200}" y1="9" x2="{left + 216}" y2="9" stroke="#e07b00" stroke-width="2"/>'
        f'<text x="{left + 220}" y="13" font-size="11">total added</text></svg>'
    )
    return Markup("".join(parts))


def links(layers: Sequence[str], adapters: Sequence[AdapterView], links: Sequence[LinkView]) -> Markup:
    """Per layer, each stage's discriminator D(index) with a line to the adapter A(index) it routes to
    (both counted from 0, as the API counts them); an adapter sits under the stage that added it,
    auxiliary links are dashed."""
    if not links:
        return Markup("")
    first = min(link.stage for link in links)  # one page of a long life starts later
    last = max(link.stage for link in links)
    stages = last - first + 1
    col, lane, left = 70, 92, 250
    width, height = left + col * stages + 20, 30 + lane * len(layers)
    added = {(a.layer, a.index): a for a in adapters}
    parts = [
        f'<svg id="links-chart" class="chart" xmlns="http://www.w3.org/2000/svg" role="img" '
        f'viewBox="0 0 {width} {height}" width="{width}" height="{height}" {FONT} '
        'aria-label="discriminators (top, one per stage) and the adapters they route to (bottom)">',
    ]
    for m in range(first, last + 1):
        parts.append(
            f'<text x="{left + col * (m - first + 0.5)}" y="16" text-anchor="middle" font-size="12" '
            f'fill="#555">stage {m}</text>'
        )
    for i, layer in enumerate(layers):
        base = 30 + lane * i
        d_y, a_y = base + 16, base + 62
        parts.append(
            f'<rect x="0" y="{base}" width="{width}" height="{lane - 6}" '
            f'fill="{"#fafafa" if i % 2 else "#fff"}"/>'
            f'<text x="{left - 12}" y="{base + 42}" text-anchor="end" font-size="12">'
            f"{escape(_clip(layer, 34))}<title>{escape(layer)}</title></text>"
        )
        for link in (k for k in links if k.layer == layer):
            adapter = added.get((layer, link.adapter))
            dx = left + col * (link.stage - first + 0.5)
            ax = left + col * ((adapter.stage if adapter else link.stage) - first + 0.5)
            dash = ' stroke-dasharray="4 3"' if link.auxiliary else ""
            parts.append(
                f'<g class="link" data-layer="{escape(layer)}" data-stage="{link.stage}" '
                f'data-adapter="{link.adapter}" data-auxiliary="{str(link.auxiliary).lower()}">'
                f'<line x1="{dx}" y1="{d_y + 9}" x2="{ax}" y2="{a_y - 10}" stroke="#666"{dash}/>'
                f'<circle cx="{dx}" cy="{d_y}" r="10" fill="{"#fff" if link.auxiliary else "#5ec962"}" '
                f'stroke="#2a7a3a"/>'
                f'<text x="{dx}" y="{d_y + 4}" text-anchor="middle" font-size="10">'
                f"D{link.discriminator}</text>"
                f"<title>discriminator {link.discriminator} (stage {link.stage}) → adapter {link.adapter}"
                f"{' (auxiliary)' if link.auxiliary else ''}; error mean {link.running_mean:.4g}, "
                f"std {link.running_std:.4g}"
                + ("" if link.effective_std is None else f", effective std {link.effective_std:.4g}")
                + "</title></g>"
            )
        for adapter in (a for a in adapters if a.layer == layer):
            ax = left + col * (adapter.stage - first + 0.5)
            parts.append(
                f'<g class="adapter" data-layer="{escape(layer)}" data-index="{adapter.index}">'
                f'<rect x="{ax - 16}" y="{a_y - 10}" width="32" height="20" rx="4" fill="#3b528b"/>'
                f'<text x="{ax}" y="{a_y + 4}" text-anchor="middle" font-size="11" fill="#fff">'
                f"A{adapter.index}</text><title>adapter {adapter.index} of {escape(layer)}, added by "
                f"stage {adapter.stage}: {adapter.num_params:,} parameters</title></g>"
            )
    parts.append("</svg>")
    return Markup("".join(parts))


def sparkline(
    values: Sequence[float | None],
    label: str,
    unit: str,
    element_id: str,
    *,
    scale: tuple[float, float] | None = None,
    threshold: float | None = None,
    threshold_label: str = "threshold",
) -> Markup:
    """A small line of recent values, oldest on the left. ``scale`` fixes the vertical range (else the
    values' own); ``threshold`` draws a dashed line there, labelled, and values from it on are marked."""
    points = [(i, v) for i, v in enumerate(values) if v is not None]
    if not points:
        return Markup("")
    width, height, pad = 300, 48, 4
    low, high = min(v for _, v in points), max(v for _, v in points)
    bottom, top = scale if scale is not None else (low, high)
    span = (top - bottom) or 1.0
    scale_x = (width - 2 * pad) / max(len(values) - 1, 1)

    def y(value: float) -> float:
        return pad + (height - 2 * pad) * (1 - (min(max(value, bottom), top) - bottom) / span)

    coords = " ".join(f"{pad + i * scale_x:.1f},{y(v):.1f}" for i, v in points)
    parts = [
        f'<svg id="{element_id}" class="spark" xmlns="http://www.w3.org/2000/svg" role="img" '
        f'viewBox="0 0 {width} {height}" width="{width}" height="{height}" '
        f'aria-label="{escape(label)} of the recent act calls, oldest first">'
        f'<rect width="{width}" height="{height}" fill="#fafafa"/>'
    ]
    if threshold is not None:
        parts.append(
            f'<line class="threshold" data-threshold="{threshold:g}" x1="0" y1="{y(threshold):.1f}" '
            f'x2="{width}" y2="{y(threshold):.1f}" stroke="#a52521" stroke-dasharray="4 3"/>'
            f'<text x="{width - 2}" y="{y(threshold) - 2:.1f}" text-anchor="end" font-size="9" '
            f'fill="#a52521" {FONT}>{escape(threshold_label)} {threshold:g}</text>'
        )
    parts.append(f'<polyline points="{coords}" fill="none" stroke="#3b528b" stroke-width="1.5"/>')
    if threshold is not None:
        parts.extend(
            f'<circle class="flagged" cx="{pad + i * scale_x:.1f}" cy="{y(v):.1f}" r="2.5" fill="#a52521"/>'
            for i, v in points
            if v >= threshold
        )
    parts.append(f"<title>{escape(label)}: {low:.3g} to {high:.3g} {escape(unit)}</title></svg>")
    return Markup("".join(parts))
