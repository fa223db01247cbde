"""Pure, synchronous estimators: arrays in, arrays out, no I/O and no clocks."""
