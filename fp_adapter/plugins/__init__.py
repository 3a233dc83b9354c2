"""The plug-in system (pluggy): hook specifications, the manager that loads built-ins, entry points
and files, the built-in plug-in, and the global-policy interface that plug-ins implement."""
