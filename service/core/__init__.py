"""The method without HTTP: geometry, bodies, reaching field, networks, optimisation, metrics."""
