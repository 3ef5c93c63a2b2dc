"""The drive bus: CANopen CiA-402 master, its clock, frames, budget and the socketcand hub."""
