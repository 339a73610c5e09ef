"""The simulated world: panorama manifests, the camera-view renderer, imperfections."""
