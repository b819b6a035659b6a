"""Generated from proto/ by service/gen_proto.py; do not edit."""
