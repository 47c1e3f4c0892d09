"""The simulated shelf: the demo's world, the renderer that draws it, random bench scenes and the
synthetic camera. It needs both the pose core (the pattern standard, the geometry) and the camera
interface of `drivers/`, so it sits above both; `drivers/` never imports it."""
