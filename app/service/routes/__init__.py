"""One router per resource: poses, tags, detect, health, metrics, websocket."""
