"""FES Station server: settings, persistence, security, the control runtime and the API."""
