"""Generated MAVLink dialect ``mavguard`` (common.xml + our messages); see mavguard.xml."""
