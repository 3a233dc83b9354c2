"""Policies across process boundaries: openpi's websocket protocol, ``fp-adapter serve``, LeRobot
checkpoints as global policies and the policy specs (``ws://``, ``lerobot:``) that name them."""
