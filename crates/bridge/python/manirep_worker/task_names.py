"""The names of the MuJoCo suites' tasks: `<family>:<task>[:<view>+<view>...][:ood-object][:ood-light][:SIZE]`."""

from .ood import split_flags

SIZE = 84


def parse_task(task, family, names, views, unit="task"):
    """(task, views or None for the default, render size, knobs) of a task name of `family`,
    whose tasks are `names` and views `views`; anything else is refused in one line."""
    parts, flags = split_flags(task.split(":"))
    size, named = SIZE, None
    if len(parts) > 2 and parts[-1].isdigit():
        size = int(parts.pop())
    if len(parts) == 3:
        named = parts.pop().split("+")
    bad = named is not None and not all(v in views for v in named)
    if len(parts) != 2 or parts[0] != family or parts[1] not in names or bad or not 16 <= size <= 512:
        raise ValueError(
            f"unknown {family} task '{task}' ({family}:<{unit}>[:<view>+...][:ood-object][:ood-light][:SIZE], SIZE 16-512; "
            f"{unit}s: {', '.join(names)}; views: {', '.join(views)})"
        )
    return parts[1], named, size, flags


def choose_views(task, family, names, model, data, free, options, defaults, unit="task"):
    """(task, views, render size, knobs) of a task name whose views are the model's cameras and
    the free views `free`: the name's views, else `options["cameras"]`, else `defaults`."""
    from .mujoco_views import Views

    probe = Views(model, data, 16, free=free)
    views = probe.names()
    probe.close()
    name, named, size, flags = parse_task(task, family, names, views, unit)
    cameras = list(named or options.get("cameras", defaults))
    unknown = [c for c in cameras if c not in views]
    if unknown or not cameras:
        raise ValueError(f"{family}: unknown views {unknown} (views: {', '.join(views)})")
    return name, cameras, size, flags
