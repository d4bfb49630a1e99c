"""The rejection summary of ``acapkit tree validate`` and ``acapkit preprocess``.

Per check, how many shapes it rejected and, where an option would admit them, which:
``--max-children N`` for parents with too many children, a label set built from the
shapes (``acapkit semantics``, then ``--semantics``) for labels outside the category's.
"""


def admit_hint(check, most_children=None, categories=(), inputs=()):
    """What would admit the shapes a check rejected, or "" when no option does.

    Parameters
    ----------
    check : str                  one of :data:`acapkit.parts.tree.CHECKS` (or "unreadable")
    most_children : int or None  the most children under one parent in those shapes
    categories : iterable of str or None   the label sets they were checked against
                                 (None: no known category had their root)
    inputs : sequence of str     the command's inputs, for the ``acapkit semantics`` line
    """
    if check == "too_many_children":
        if most_children is None:
            return "a larger --max-children would admit them"
        return f"up to {most_children} children: --max-children {most_children} would admit them"
    if check == "unknown_label":
        names = sorted({"no known category" if c is None else c for c in categories}) or ["the semantics"]
        shown = " ".join(inputs[:2]) + (" ..." if len(inputs) > 2 else "") if inputs else "INPUT..."
        return (
            f"labels outside {', '.join(names)}: acapkit semantics {shown} -o labels.txt, then --semantics labels.txt"
        )
    return ""


def summary_line(check, shapes, hint="", width=18):
    """``  too_many_children  2 shapes (up to 15 children: ...)``."""
    line = f"  {check:<{width}} {shapes} shape{'' if shapes == 1 else 's'}"
    return f"{line} ({hint})" if hint else line
