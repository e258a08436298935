"""The Open3D editor (not built yet; see README "Status")."""
