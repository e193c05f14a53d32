"""Memory benchmark environments, registered with gymnasium under the ``sb3_memo/`` namespace."""
