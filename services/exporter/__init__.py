"""exporter: the fused output for the tools people already use (REST, WebSocket, UDP, VMC, BVH)."""
