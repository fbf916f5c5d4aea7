"""HTTP layer: app factory, routers, schemas, error handlers. Converts JSON to core types at the boundary."""
