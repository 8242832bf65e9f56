"""Draw the statechart from the same declaration that builds the machine.

Two renderers, one source:

* `mermaid()` writes Mermaid text itself: deterministic (declaration order), nested states, guards
  and actions on edges, and highlighting of nested states (transitions 0.9.3's Mermaid engine only
  highlights top-level states and drops unlabelled edges). It is the committed snapshot.
* `graphviz_graph()` asks transitions' GraphMachine (`show_conditions=True`) to build a graphviz
  Digraph of a machine built by `build_machine`, so dot/svg/png show exactly what runs.

Both can mark the `active` state and a `path` of visited leaf states (a replay); graphviz also
colours the edges the path took.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Literal

from powderbot.statecharts.weighing import SEP, WEIGHING, Statechart, StateSpec, TransitionSpec

if TYPE_CHECKING:  # graphviz and transitions load only to draw a graph (the CLI offers FORMATS first)
    import graphviz

Format = Literal["mermaid", "dot", "svg", "png"]
FORMATS: tuple[Format, ...] = ("mermaid", "dot", "svg", "png")

_MERMAID_STYLES = (
    "classDef visited fill:azure,stroke:blue,color:blue",
    "classDef active fill:darksalmon,stroke:red,color:black,stroke-width:3px",
)


def _check_states(chart: Statechart, active: str | None, path: Sequence[str]) -> None:
    known = set(chart.state_names())
    unknown = [s for s in (*path, *([active] if active else [])) if s not in known]
    if unknown:
        raise ValueError(f"not states of {chart.name!r}: {unknown}")


def path_edges(chart: Statechart, path: Sequence[str]) -> list[TransitionSpec]:
    """The declared transitions a sequence of visited leaf states took (first match per step)."""
    edges: list[TransitionSpec] = []
    for before, after in zip(path, path[1:], strict=False):
        candidates = chart.edges_between(before, after)
        if not candidates:
            raise ValueError(f"no transition of {chart.name!r} goes from {before} to {after}")
        edges.append(candidates[0])
    return edges


def edge_label(t: TransitionSpec, chart: Statechart = WEIGHING) -> str:
    """`trigger [guard & !unless] / before, after`; an unguarded fallback reads `[else]`."""
    label = t.trigger
    guards = [*t.conditions, *(f"!{u}" for u in t.unless)]
    if not guards and _is_fallback(t, chart):
        guards = ["else"]
    if guards:
        label += f" [{' & '.join(guards)}]"
    actions = [*t.before, *t.after]
    if actions:
        label += f" / {', '.join(actions)}"
    return label


def _is_fallback(t: TransitionSpec, chart: Statechart) -> bool:
    siblings = [o for o in chart.transitions if (o.trigger, o.source) == (t.trigger, t.source)]
    return siblings.index(t) > 0 if t in siblings else False


def _state_label(spec: StateSpec) -> str:
    lines = [spec.name]
    if spec.activity:
        lines.append(f"do: {spec.activity}")
    if spec.watchdog:
        lines.append(f"watchdog: {spec.watchdog}")
    return "\\n".join(lines)


def mermaid(chart: Statechart = WEIGHING, *, active: str | None = None, path: Sequence[str] = ()) -> str:
    """Mermaid `stateDiagram-v2` text; identical input gives byte-identical output."""
    _check_states(chart, active, path)
    path_edges(chart, path)
    out = ["---", f"title: {chart.name}", "---", "stateDiagram-v2"]

    def states(prefix: str, specs: tuple[StateSpec, ...], indent: str) -> None:
        for spec in specs:
            full = f"{prefix}{SEP}{spec.name}" if prefix else spec.name
            out.append(f'{indent}state "{_state_label(spec)}" as {full}')
            if spec.children:
                out.append(f"{indent}state {full} {{")
                out.append(f"{indent}  [*] --> {full}{SEP}{spec.initial_child}")
                states(full, spec.children, indent + "  ")
                out.append(f"{indent}}}")

    out.append(f"  [*] --> {chart.initial}")
    states("", chart.states, "  ")
    for t in chart.transitions:
        out.append(f"  {t.source} --> {t.dest}: {edge_label(t, chart)}")
    if active or path:
        out.extend(f"  {style}" for style in _MERMAID_STYLES)
        visited = [s for s in dict.fromkeys(path) if s != active]
        if visited:
            out.append(f"  class {','.join(visited)} visited")
        if active:
            out.append(f"  class {active} active")
    return "\n".join(out) + "\n"


class _Inert:
    """A model for drawing only: the machine never fires an event on it."""


def graphviz_graph(
    chart: Statechart = WEIGHING, *, active: str | None = None, path: Sequence[str] = ()
) -> graphviz.Digraph:
    """The chart as transitions draws it, with `active` and the `path` (states and edges) marked."""
    from powderbot.statecharts.factory import build_machine

    _check_states(chart, active, path)
    edges = path_edges(chart, path)
    model: Any = _Inert()
    machine = build_machine(model, graph=True, chart=chart)
    if active:
        machine.set_state(active, model)
    model.get_graph(force_new=True)  # a fresh graph with the current state styled 'active'
    graph: Any = machine.model_graphs[id(model)]  # transitions' graphviz graph
    for state in path:
        if state != getattr(model, machine.model_attribute):
            graph.custom_styles["node"][state] = "previous"
    for t in edges:
        graph.custom_styles["edge"][t.source][t.dest] = "previous"
    return model.get_graph()


def render(
    fmt: Format, chart: Statechart = WEIGHING, *, active: str | None = None, path: Sequence[str] = ()
) -> bytes:
    """The diagram in `fmt` (mermaid and dot are text, svg is XML text, png is binary)."""
    if fmt == "mermaid":
        return mermaid(chart, active=active, path=path).encode()
    digraph = graphviz_graph(chart, active=active, path=path)
    if fmt == "dot":
        out: bytes = digraph.source.encode()
        return out
    if fmt in ("svg", "png"):
        out = digraph.pipe(format=fmt)
        return out
    raise ValueError(f"unknown diagram format {fmt!r}; choose from {', '.join(FORMATS)}")
