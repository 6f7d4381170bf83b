"""torch state_dict <-> NNX state conversion and parity reports. Torch layouts exist only here and in tests."""
