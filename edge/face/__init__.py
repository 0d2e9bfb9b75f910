"""The controller's own OPC UA server face to the DCS (docs/FACE.md)."""
