"""The episode runner: clients of the services that run whole episodes (``pick_place``, ``lift``).

``client.Stack`` is the typed client; ``task`` binds a task file's episode to a scene's fixture
frames; ``toolkit`` holds what every episode shares (clock, recorder, failure, result). A runner
imports ``common`` and this package only: what it needs from a service it asks over the bus.
"""
