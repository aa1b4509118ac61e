"""The clinician UI, built with viser (DESIGN.md §1-§3): subject, calibration, tuning, live plots.

The UI is a later issue; this package holds it so the layout matches the design card.
"""
