"""AR scene for any headset client and the browser view that stands in for the HoloLens.

``scene``  builds the scene (organ meshes, template, needle paths and targets,
           registration) and serves it as the Zenoh queryable seed/ar/scene.
``bridge`` forwards the live topics (plan/active, robot/state, safety/state,
           registration/live) to browsers over a WebSocket and serves the
           static three.js page from ``static/`` on localhost.
"""
