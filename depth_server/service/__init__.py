"""The gRPC depth service: scene store, durable job queue, servicer."""
