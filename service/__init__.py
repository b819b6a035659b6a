"""RIDE serving: sessions and their limits, the gRPC server, the client SDK (no torch)."""
