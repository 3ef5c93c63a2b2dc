"""The machine model: pose maths, frame pulleys, layered winches, tension distribution, the cable robot."""
