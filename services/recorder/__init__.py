"""recorder: every data stream -> one MCAP file per episode (Foxglove-ready), plus export and report tools."""
