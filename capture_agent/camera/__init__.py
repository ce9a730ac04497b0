"""Camera backends behind one narrow interface: :class:`capture_agent.camera.base.Camera`."""
