# A universally unique identifier (RFC 4122), as unique_identifier_msgs defines it.
uint8[16] uuid
