"""Commander and executor on two hosts of this machine, across an impaired link."""
