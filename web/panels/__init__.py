"""The clinician UI's panels: one module each, each with a ``build(context) -> Panel``."""
