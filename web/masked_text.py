"""A text input whose characters are drawn as dots, for the login form's password.

viser 1.1.1's text input has no password type. Its row is a flex box holding a
``<label for=UUID>`` (the handle's id) and the input, so one rule of CSS, sent once beside the
input as an HTML element of the form, masks exactly that input. The handle's id is viser's
private ``_impl.uuid``: viser is pinned exactly. What is typed still travels on the UI's socket
as any field does (as the REST login's form does on its HTTP connection); the mask keeps it off
the screen, which is what a therapist typing next to a patient or a colleague needs.
"""

from __future__ import annotations

import viser


def add_masked_text(gui: viser.GuiApi, label: str) -> viser.GuiTextHandle:
    """Add a text input labelled ``label`` whose value is shown as dots."""
    handle = gui.add_text(label, "")
    uuid = handle._impl.uuid  # viser has no public id for the label's target
    gui.add_html(
        "<style>"
        f'.mantine-Flex-root:has(label[for="{uuid}"]) input '
        "{ -webkit-text-security: disc; }"
        "</style>"
    )
    return handle
