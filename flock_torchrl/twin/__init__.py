"""The digital twin (docs/digital_twin.md): a simulated fleet of rotorpy multirotors speaking
MAVLink over UDP (`fleet`), impaired links in the packet path (`links`), and the twin server
that estimates the fleet's state, mirrors it in a `FlockingEnv` and commands it (`server`)."""
