"""The broken-input corpus (issue 16): requests a client can get wrong, each with the 4xx problem it must get."""
