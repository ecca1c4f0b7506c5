"""The viser browser app. It holds no control logic: it mirrors the scene and calls plain methods."""
