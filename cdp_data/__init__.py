"""cdp_data — episode recording, segmentation, training shards and reports."""
