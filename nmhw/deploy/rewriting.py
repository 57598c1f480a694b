"""Rewriting: the parsed copy of a model with its MVM layers swapped for hardware modules.

The last step of building a chip (parse → plan → build → rewrite): each layer's site in the
copy (``parsing.py``) gets the module built for it; everything else stays on the host. A
submodule is replaced in place, keeping its name; an MVM op in a ``torch.export`` graph becomes a
call of the module, added to the graph's owner as ``mvm_<node>``.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import fx, nn

from nmhw.deploy.parsing import ParsedModel


def rewrite(parsed: ParsedModel, modules: Sequence[nn.Module]) -> nn.Module:
    """``parsed.root`` with the layer of each site swapped for its module (``modules`` in the
    sites' order); a model that is a single layer becomes that layer's module."""
    (first, *rest) = parsed.sites
    if not rest and first.node is None and not first.layer.name:
        return modules[0]
    for site, module in zip(parsed.sites, modules, strict=True):
        if site.node is None:
            _set_submodule(parsed.root, site.layer.name, module)
        else:
            _replace_node(site.owner, site.node, module)
    for owner in dict.fromkeys(site.owner for site in parsed.sites if site.node is not None):
        owner.graph.eliminate_dead_code()
        owner.graph.lint()
        if hasattr(owner, "finalize"):  # torch.export's InterpreterModule
            owner.finalize()
        elif isinstance(owner, fx.GraphModule):
            owner.recompile()
    return parsed.root


def _replace_node(owner: nn.Module, node: fx.Node, module: nn.Module) -> None:
    attr = f"mvm_{node.name}"
    owner.add_module(attr, module)
    twin = getattr(owner, "graph_module", None)  # an InterpreterModule's codegen twin
    if isinstance(twin, nn.Module) and twin is not owner:
        twin.add_module(attr, module)
    graph = owner.graph
    with graph.inserting_before(node):
        call = graph.create_node("call_module", attr, (node.args[0],), name=attr)
    node.replace_all_uses_with(call)
    graph.erase_node(node)


def _set_submodule(root: nn.Module, name: str, module: nn.Module) -> None:
    parent, _, child = name.rpartition(".")
    setattr(root.get_submodule(parent) if parent else root, child, module)
