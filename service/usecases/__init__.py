"""Use cases: one module per endpoint or job kind (validate → core → response), called by routers and job
handlers alike; :mod:`service.usecases.common` holds the rules they share."""
