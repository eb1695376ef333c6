"""MAVLink 2 message signing shared by the companion and the simulator (neither imports the other).

Placeholder package: the signing implementation lands here (key files, sign, verify-then-timestamp).
"""
