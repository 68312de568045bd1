"""Protocol v1: this project's own four-frame CAN protocol (docs/protocol.md): the codec and the device backend."""
