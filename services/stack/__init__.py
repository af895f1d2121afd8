"""The whole stack: one topology description (``topology``), the Zenoh router (``router``), the
local supervisor behind ``stagehil up`` (``supervisor``) and the liveliness listing behind
``stagehil status`` (``status``)."""
