"""The operator link over zenoh: protocol v1, the station's end and the operator's end.

Message codecs and the command gate are pure; sessions, publishers and subscribers use
eclipse-zenoh; operator scripts are PyYAML, the keyboard operator curses. Imports the
foundation modules only — no field, no control law, never pydrake.
"""
