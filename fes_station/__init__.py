"""The entry point, above every layer: the ``fes-station`` program (:mod:`fes_station.cli`) and
the composition root of a running station (:mod:`fes_station.serve`), which builds the station's
devices, the API (``server``) and the clinician UI (``web``) and runs them."""
