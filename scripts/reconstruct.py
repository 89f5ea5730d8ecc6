def entrypoint():
    print("stub")
