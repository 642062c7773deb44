"""bonestream service: the asyncio shell, the sans-IO session core and the wire codecs."""
